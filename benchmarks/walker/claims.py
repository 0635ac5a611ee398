"""
Every claim of the paper's Figure 4 that benchmarks/walker/README.md reads, by the rules it fixed before the runs
finished ("How each claim will be read"), from the report that ``analyze`` wrote (``scores.csv``,
``probability_of_improvement.csv``) and the runs' logged truncation lengths.

    python benchmarks/walker/claims.py --report benchmarks/walker --log-dir /root/t4-bench/walker/logs \
        --out benchmarks/walker/claims.md

- Probabilities of improvement of T4 over each baseline: ``probability_of_improvement.csv`` as it is.
- Those of SAC-PQL and SB3's ``n_steps=5`` over one-step SAC (not in the report, which compares T4 with the
  baselines): computed here from ``scores.csv`` with the report's function and bootstrap (95% stratified CIs,
  ``--reps`` resamples, seed 0).
- Truncation length: the mean ``train/trace_length`` per seed in the first ``--window`` training steps after the
  warm-up and in the last ``--window``; the spread is the larger of the two intervals' standard deviations of the seed
  means (ddof 1), the stricter reading of the rule; the standard deviation of the per-seed change is given beside it.
- TQC-T4 against TQC: the probabilities of improvement of the report, and (not a claim) the ratio of the median run
  times per machine, from ``wall_times.csv``.

A reading made on fewer seeds than the preset's (runs still going) is marked interim, with the fewest seeds it used.

Beside ``claims.md``, ``claims.csv`` holds every reading in machine-readable form, one row per id (what the README's,
the notes' and the docs' claim sentences cite, ``tests/test_claims.py``): ``<score>:<x>><y>`` for a probability of
improvement P(X > Y) (reading ``better`` when its CI lies above 0.5, ``worse`` below, ``undecided`` otherwise) and
``<claim>:<subject>`` for a claim read by its rule (``supported``, ``contradicted``, ``undecided``): ``strong`` and
``faster`` per T4 variant, ``underperform`` per non-conservative method, ``contracts`` per T4 variant (value: the
change of the mean truncation length; low and high: its first and last interval means) and ``backbone`` per score.
"""

from __future__ import annotations

import argparse
import csv
import shlex
import sys
from pathlib import Path

import numpy as np
import pandas as pd

from sb3_t4.experiments.analysis import load_runs
from sb3_t4.experiments.analysis.scores import probability_of_improvement
from sb3_t4.experiments.presets import get_preset

TAG = "train/trace_length"
BASELINES = ("sac", "sac_n5", "sac_pql")
NON_CONSERVATIVE = ("sac_pql", "sac_n5")
T4_SAC = ("sac_t4", "sac_t4_coupling", "sac_t4_k20_c8")


def reading(low: float, high: float) -> str:
    """A claim that X is better than Y: supported when the CI of P(X > Y) lies above 0.5, contradicted below."""
    return "supported" if low > 0.5 else "contradicted" if high < 0.5 else "undecided"


def comparison(low: float, high: float) -> str:
    """P(X > Y) read on its own: ``better`` when its CI lies above 0.5, ``worse`` below, ``undecided`` otherwise."""
    return {"supported": "better", "contradicted": "worse", "undecided": "undecided"}[reading(low, high)]


class Readings:
    """The rows of ``claims.csv``: ``id -> (statement, reading, value, low, high, seeds)``."""

    COLUMNS = ("id", "statement", "reading", "value", "low", "high", "seeds")

    def __init__(self) -> None:
        self.rows: dict[str, dict[str, object]] = {}

    def add(self, key: str, statement: str, reading: str, value: float, low: float, high: float, seeds: str) -> None:
        row = {"id": key, "statement": statement, "reading": reading, "value": value, "low": low, "high": high}
        self.rows[key] = {**row, "seeds": seeds}

    def pair(self, score: str, x: str, y: str, point: float, low: float, high: float, seeds: str) -> None:
        self.add(f"{score}:{x}>{y}", f"P({x} > {y}), {score} score", comparison(low, high), point, low, high, seeds)

    def write(self, path: Path, command: str) -> None:
        with open(path, "w", newline="") as file:
            file.write(f"# command: {command}\n")
            writer = csv.DictWriter(file, fieldnames=self.COLUMNS)
            writer.writeheader()
            for row in self.rows.values():
                writer.writerow({k: ("" if v != v else f"{v:.6g}") if isinstance(v, float) else v for k, v in row.items()})


def header(title: str, command: str, seeds: dict[str, int]) -> list[str]:
    """The first lines of a claims file: its title, the command that wrote it and the seeds per variant."""
    return [
        f"# {title}",
        "",
        f"Command: `{command}`",
        "",
        "Seeds per variant: " + ", ".join(f"{variant} {n}" for variant, n in sorted(seeds.items())) + ". A CI is the "
        "95% stratified-bootstrap interval; P(X > Y) > 0.5 favours X.",
        "",
    ]


def finish(lines: list[str], readings: Readings, out: Path | None, command: str) -> None:
    """Print the claims file; with ``out``, write it there and its readings beside it (``claims.csv``)."""
    if out:
        lines = [*lines, f"Every reading above, by id: `{out.with_suffix('.csv').name}`.", ""]
    text = "\n".join(lines).rstrip("\n") + "\n"
    print(text, end="")
    if out:
        out.write_text(text)
        readings.write(out.with_suffix(".csv"), command)


def interval_mean(steps: np.ndarray, values: np.ndarray, low: int, high: int) -> float:
    """The mean of the values logged at steps in ``(low, high]``."""
    inside = (steps > low) & (steps <= high)
    if not inside.any():
        raise ValueError(f"no {TAG} logged in ({low}, {high}]")
    return float(np.mean(values[inside]))


def _csv(path: Path) -> pd.DataFrame:
    return pd.read_csv(path, comment="#")


class Seeds:
    """Seeds finished per variant, and the preset's number: a reading on fewer is marked interim."""

    def __init__(self, found: dict[str, int], expected: int) -> None:
        self.found, self.expected = found, expected

    def of(self, *variants: str) -> str:
        """The seeds of each variant, e.g. ``5, 5``."""
        return ", ".join(str(self.found.get(variant, 0)) for variant in variants)

    def mark(self, *variants: str) -> str:
        fewest = min(self.found.get(variant, 0) for variant in variants)
        return f" (interim: {fewest} of {self.expected} seeds)" if fewest < self.expected else ""


class Pairs:
    """P(X > Y) of any two variants of ``scores.csv`` (``pairs(score, x, y)``: point, low, high), each computed once,
    with the report's function and bootstrap (``reps`` resamples where the CI cannot be exact, seed 0)."""

    def __init__(self, scores: pd.DataFrame, reps: int) -> None:
        self.scores, self.reps = scores, reps
        self.envs = sorted(scores.env.unique())
        self.variants = set(scores.variant)
        self._found: dict[tuple[str, str, str], tuple[float, float, float]] = {}

    def has(self, *variants: str) -> bool:
        return all(variant in self.variants for variant in variants)

    def matrix(self, variant: str, score: str) -> np.ndarray:
        table = self.scores[self.scores.variant == variant].pivot(index="seed", columns="env", values=score)
        return table.dropna()[self.envs].to_numpy(dtype=float)

    def __call__(self, score: str, x: str, y: str) -> tuple[float, float, float]:
        key = (score, x, y)
        if key not in self._found:
            pair = {"pair": (self.matrix(x, score), self.matrix(y, score))}
            self._found[key] = probability_of_improvement(pair, reps=self.reps)["pair"]
        return self._found[key]


def _p(row: pd.Series) -> str:
    return f"{row.p_x_better:.2f} [{row.ci_low:.2f}, {row.ci_high:.2f}]"


def t4_claims(poi: pd.DataFrame, seeds: Seeds, lines: list[str], readings: Readings) -> None:
    """Strong final performance and faster convergence, per T4 variant, against each SAC baseline."""
    for score, claim in (("final", "consistently achieves strong performance"), ("auc", "converges faster")):
        lines += [
            f'### "SAC-T4 {claim}" ({score})',
            "",
            "| T4 variant | " + " | ".join(f"P(T4 > {base})" for base in BASELINES) + " | reading |",
            "|---|---|---|---|---|",
        ]
        for t4 in T4_SAC:
            rows = poi[(poi.score == score) & (poi.x == t4) & poi.y.isin(BASELINES)].set_index("y")
            if len(rows) < len(BASELINES):
                continue
            each = [reading(rows.loc[base].ci_low, rows.loc[base].ci_high) for base in BASELINES]
            overall = "contradicted" if "contradicted" in each else "supported" if set(each) == {"supported"} else "undecided"
            for base in BASELINES:
                row = rows.loc[base]
                readings.pair(score, t4, base, row.p_x_better, row.ci_low, row.ci_high, seeds.of(t4, base))
            name = "strong" if score == "final" else "faster"
            statement = f'"SAC-T4 {claim}" ({score}) for {t4}, against {", ".join(BASELINES)} (the pairs\' rows)'
            nan = float("nan")
            readings.add(f"{name}:{t4}", statement, overall, nan, nan, nan, seeds.of(t4, *BASELINES))
            lines.append(
                f"| {t4} | "
                + " | ".join(_p(rows.loc[base]) for base in BASELINES)
                + f" | **{overall}**{seeds.mark(t4, *BASELINES)} |"
            )
        lines.append("")
    lines += [
        "Score at 50% of the budget (given with the AUC reading):",
        "",
        "| T4 variant | " + " | ".join(f"P(T4 > {base})" for base in BASELINES) + " |",
        "|---|---|---|---|",
    ]
    for t4 in T4_SAC:
        rows = poi[(poi.score == "early_50") & (poi.x == t4) & poi.y.isin(BASELINES)].set_index("y")
        if len(rows) == len(BASELINES):
            lines.append(f"| {t4} | " + " | ".join(_p(rows.loc[base]) for base in BASELINES) + " |")
            for base in BASELINES:
                row = rows.loc[base]
                readings.pair("early_50", t4, base, row.p_x_better, row.ci_low, row.ci_high, seeds.of(t4, base))
    lines.append("")


def backbone_claim(poi: pd.DataFrame, seeds: Seeds, lines: list[str], readings: Readings) -> bool:
    """TQC-T4 against one-step TQC, on the final score and the AUC; False when the report does not compare them."""
    rows = poi[(poi.x == "tqc_t4") & (poi.y == "tqc")].set_index("score")
    if rows.empty:
        return False
    lines += [
        '### "T4 helps on another backbone" (TQC-T4 against TQC)',
        "",
        "| score | P(TQC-T4 > TQC) | reading |",
        "|---|---|---|",
    ]
    for score in ("final", "auc", "early_50"):
        if score in rows.index:
            row = rows.loc[score]
            readings.pair(score, "tqc_t4", "tqc", row.p_x_better, row.ci_low, row.ci_high, seeds.of("tqc_t4", "tqc"))
            if score != "early_50":
                statement = f'"T4 helps on another backbone" (TQC-T4 against TQC, {score}): P(TQC-T4 > TQC)'
                claim = reading(row.ci_low, row.ci_high)
                readings.add(
                    f"backbone:{score}", statement, claim, row.p_x_better, row.ci_low, row.ci_high, seeds.of("tqc", "tqc_t4")
                )
            lines.append(
                f"| {score} | {_p(row)} | "
                + (
                    f"**{reading(row.ci_low, row.ci_high)}**{seeds.mark('tqc', 'tqc_t4')} |"
                    if score != "early_50"
                    else "(given) |"
                )
            )
    lines.append("")
    return True


def backbone_wall_clock(walls: pd.DataFrame, lines: list[str]) -> None:
    """TQC-T4's median run time over one-step TQC's, per machine (hardware and package version) that ran both."""
    both = walls[walls.variant.isin(("tqc", "tqc_t4"))]
    rows = []
    for machine, runs in both.groupby("machine", sort=True):
        minutes = {v: runs[runs.variant == v].wall_time_s.to_numpy() / 60 for v in ("tqc", "tqc_t4")}
        if all(len(m) for m in minutes.values()):
            ratio = np.median(minutes["tqc_t4"]) / np.median(minutes["tqc"])
            rows.append(
                f"| {machine} | {len(minutes['tqc'])} | {np.median(minutes['tqc']):.1f} | {len(minutes['tqc_t4'])} | "
                f"{np.median(minutes['tqc_t4']):.1f} | {ratio:.2f}x |"
            )
    if not rows:
        return
    lines += [
        "Wall clock (not read as a claim): median minutes per run, from `wall_times.csv` (a resumed run counts the "
        "compute time of its segments); the README says how the runs shared the machine.",
        "",
        "| machine | TQC runs | TQC median | TQC-T4 runs | TQC-T4 median | TQC-T4 / TQC |",
        "|---|---|---|---|---|---|",
        *rows,
        "",
    ]


def non_conservative_claim(scores: pd.DataFrame, reps: int, seeds: Seeds, lines: list[str], readings: Readings) -> None:
    """SAC-PQL and SB3's n_steps=5 against one-step SAC, final score: the claim is that they underperform it."""
    envs = sorted(scores.env.unique())

    def matrix(variant: str) -> np.ndarray:
        table = scores[scores.variant == variant].pivot(index="seed", columns="env", values="final")
        return table.dropna()[envs].to_numpy(dtype=float)

    if "sac" not in set(scores.variant):
        return
    pairs = {f"{v} > sac": (matrix(v), matrix("sac")) for v in NON_CONSERVATIVE if v in set(scores.variant)}
    found = probability_of_improvement(pairs, reps=reps)
    lines += [
        '### "Non-conservative methods ... often underperform even the one-step SAC baseline" (final)',
        "",
        "| method | seeds | P(method > one-step SAC) | reading of the claim |",
        "|---|---|---|---|",
    ]
    for name, (point, low, high) in found.items():
        method = name.split(" > ")[0]
        # The claim is that the method is worse: supported when P(method > SAC) lies below 0.5.
        claim = "supported" if high < 0.5 else "contradicted" if low > 0.5 else "undecided"
        readings.pair("final", method, "sac", point, low, high, seeds.of(method, "sac"))
        statement = f'"Non-conservative methods ... underperform one-step SAC" for {method}: P({method} > sac), final'
        readings.add(f"underperform:{method}", statement, claim, point, low, high, seeds.of(method, "sac"))
        lines.append(
            f"| {method} | {len(pairs[name][0])} | {point:.2f} [{low:.2f}, {high:.2f}] | "
            f"**{claim}**{seeds.mark(method, 'sac')} |"
        )
    lines.append("")


def trace_claim(
    log_dirs: list[str], preset: str, warmup: int, window: int, seeds: Seeds, lines: list[str], readings: Readings
) -> None:
    runs = [run for run in load_runs(log_dirs, preset=preset) if TAG in run.scalars and run.operator == "t4"]
    lines += [
        '### "The effective horizon contracts as the target policy aligns with the behavior policy"',
        "",
        f"Mean `{TAG}` per seed in env steps ({warmup}, {warmup + window}] (the first {window} training steps) and in "
        f"the last {window} steps of each run; spread: the larger of the two intervals' standard deviations of the seed "
        "means.",
        "",
        "| variant | seeds | first (per seed) | last (per seed) | first | last | change | spread | sd of change | reading |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for variant in sorted({run.variant for run in runs}):
        mine = sorted((run for run in runs if run.variant == variant), key=lambda run: run.seed)
        first = np.array([interval_mean(*run.scalars[TAG], warmup, warmup + window) for run in mine])
        last = np.array(
            [interval_mean(*run.scalars[TAG], int(run.record["steps"]) - window, int(run.record["steps"])) for run in mine]
        )
        change = float(last.mean() - first.mean())
        if len(mine) > 1:
            spread, sd_change = float(max(first.std(ddof=1), last.std(ddof=1))), float((last - first).std(ddof=1))
            claim = "supported" if change < -spread else "contradicted" if change > spread else "undecided"
            statement = f'"The effective horizon contracts" for {variant}: value the change, low and high the first and last'
            readings.add(f"contracts:{variant}", statement, claim, change, first.mean(), last.mean(), seeds.of(variant))
            claim = f"**{claim}**{seeds.mark(variant)}"
        else:
            spread, sd_change, claim = float("nan"), float("nan"), "**undecided** (one seed)"
        lines.append(
            f"| {variant} | {', '.join(str(run.seed) for run in mine)} | {', '.join(f'{v:.2f}' for v in first)} | "
            f"{', '.join(f'{v:.2f}' for v in last)} | {first.mean():.2f} | {last.mean():.2f} | {change:+.2f} | "
            f"{spread:.2f} | {sd_change:.2f} | {claim} |"
        )
    lines.append("")


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    parser = argparse.ArgumentParser(description=__doc__.strip().splitlines()[0])
    parser.add_argument("--report", type=Path, required=True, help="the folder analyze wrote")
    parser.add_argument("--log-dir", nargs="+", required=True, help="the run folders' log dirs (truncation lengths)")
    parser.add_argument("--preset", default="walker")
    parser.add_argument("--reps", type=int, default=2000)
    parser.add_argument("--warmup", type=int, default=10_000, help="learning_starts: the first interval starts there")
    parser.add_argument("--window", type=int, default=10_000)
    parser.add_argument("--out", type=Path)
    args = parser.parse_args(argv)

    command = "python benchmarks/walker/claims.py " + " ".join(shlex.quote(a) for a in argv)
    poi = _csv(args.report / "probability_of_improvement.csv")
    scores = _csv(args.report / "scores.csv")
    found = scores.groupby("variant").seed.nunique().to_dict()
    seeds = Seeds(found, len(get_preset(args.preset).seeds))
    lines = header("The claims of Figure 4, read by the rules of README.md", command, found)
    readings = Readings()
    t4_claims(poi, seeds, lines, readings)
    non_conservative_claim(scores, args.reps, seeds, lines, readings)
    trace_claim(args.log_dir, args.preset, args.warmup, args.window, seeds, lines, readings)
    if backbone_claim(poi, seeds, lines, readings):
        backbone_wall_clock(_csv(args.report / "wall_times.csv"), lines)
    finish(lines, readings, args.out, command)
    return 0


if __name__ == "__main__":
    sys.exit(main())
