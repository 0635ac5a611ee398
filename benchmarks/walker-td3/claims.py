"""
Every claim of the paper's Figure 7 that benchmarks/walker-td3/README.md reads, and its backbone comparison, by the
rules it fixed before the runs ("How each claim will be read"), from the ``scores.csv`` of one ``analyze`` over the
TD3 runs and the SAC runs of ``benchmarks/walker``, and the TD3-T4 runs' logged truncation lengths.

    python benchmarks/walker-td3/claims.py --report benchmarks/walker-td3 \
        --log-dir /root/t4-bench/walker-td3/logs --out benchmarks/walker-td3/claims.md

- Probabilities of improvement P(X > Y): computed here from ``scores.csv`` with the analysis' own function (95%
  stratified-bootstrap interval, exact over every resample where the seeds allow, else ``--reps`` resamples with seed
  0), on the final score, the AUC and the early score (at 50% of the budget, given with the AUC reading).
- Truncation length: ``benchmarks/walker/claims.py``'s reading (the mean ``train/trace_length`` per seed in the first
  ``--window`` training steps after the warm-up and in the last ``--window``), for the TD3-T4 runs of ``--log-dir``.
- Wall clock: each TD3 variant's median run time over one-step TD3's per machine, from ``wall_times.csv`` when the
  report has one; not a claim.

Beside ``claims.md``, ``claims.csv`` holds every reading by id (``tests/test_claims.py``): ``<score>:<x>><y>`` for a
P(X > Y) (``better``, ``worse``, ``undecided``) and, for the rules (``supported``, ``contradicted``, ``undecided``):
``strong:td3_t4`` and ``faster:td3_t4``, ``lags:td3_retrace``, ``underperform:<method>`` for PQL and ``n_steps=5``,
``contracts:td3_t4``, and ``differs:<score>:<baseline>`` ("T4 fares differently with TD3" against one-step and
``n_steps=5``). A reading made on fewer seeds than the preset's is marked interim.
"""

from __future__ import annotations

import argparse
import importlib.util
import shlex
import sys
from pathlib import Path

import numpy as np
import pandas as pd

from sb3_t4.experiments.presets import get_preset

# The walker grid's reading of the truncation length, its claim table and its seed counts, used as they are.
_SPEC = importlib.util.spec_from_file_location("walker_claims", Path(__file__).resolve().parents[1] / "walker" / "claims.py")
assert _SPEC is not None and _SPEC.loader is not None
walker = importlib.util.module_from_spec(_SPEC)
sys.modules[_SPEC.name] = walker
_SPEC.loader.exec_module(walker)

T4 = "td3_t4"
ONE_STEP = "td3"
BASELINES = ("td3", "td3_n5", "td3_pql", "td3_retrace")
NON_CONSERVATIVE = ("td3_pql", "td3_n5")
#: The operator pairs of the backbone comparison: (TD3 variant, SAC variant of ../walker).
BACKBONE_PAIRS = (("td3", "sac"), ("td3_n5", "sac_n5"), ("td3_pql", "sac_pql"), ("td3_t4", "sac_t4"))
#: The baselines of "T4 fares differently with TD3", on each backbone: (TD3's, SAC's).
DIFFERS_AGAINST = (("td3", "sac"), ("td3_n5", "sac_n5"))
SCORES = ("final", "auc", "early_50")


def _p(values: tuple[float, float, float]) -> str:
    return f"{values[0]:.2f} [{values[1]:.2f}, {values[2]:.2f}]"


def table(lines: list[str], title: str, columns: list[str], rows: list[str]) -> None:
    """A titled Markdown table of ``rows`` added to ``lines``; nothing when there are no rows."""
    if rows:
        lines += [title, "", "| " + " | ".join(columns) + " |", "|---" * len(columns) + "|", *rows, ""]


def all_of(readings: list[str]) -> str:
    """Better than every baseline: ``supported`` if each reads supported, ``contradicted`` if any reads contradicted."""
    return "contradicted" if "contradicted" in readings else "supported" if set(readings) == {"supported"} else "undecided"


def differs(td3: str, sac: str) -> str:
    """ "T4 fares differently with TD3", from the two backbones' ``comparison`` readings of the same pair."""
    decided = {"better", "worse"}
    if td3 in decided and sac in decided:
        return "supported" if td3 != sac else "contradicted"
    return "undecided"


def t4_claims(pairs: walker.Pairs, seeds: walker.Seeds, lines: list[str], readings: walker.Readings) -> None:
    """ "TD3-T4 consistently outperforms multi-step baselines" (final) "and achieves faster convergence" (AUC)."""
    if not pairs.has(T4, *BASELINES):
        return
    for score, name, claim in (
        ("final", "strong", "consistently outperforms multi-step baselines"),
        ("auc", "faster", "achieves faster convergence"),
        ("early_50", None, None),
    ):
        found = {base: pairs(score, T4, base) for base in BASELINES}
        title = f'### "TD3-T4 {claim}" ({score})' if claim else "Score at 50% of the budget (given with the AUC reading):"
        lines += [title, "", "| " + " | ".join(f"P(TD3-T4 > {base})" for base in BASELINES) + " | reading |"]
        lines.append("|---" * (len(BASELINES) + 1) + "|")
        for base, values in found.items():
            readings.pair(score, T4, base, *values, seeds.of(T4, base))
        overall = all_of([walker.reading(*found[base][1:]) for base in BASELINES])
        if name:
            statement = f'"TD3-T4 {claim}" ({score}), against {", ".join(BASELINES)} (the pairs\' rows)'
            readings.add(f"{name}:{T4}", statement, overall, np.nan, np.nan, np.nan, seeds.of(T4, *BASELINES))
        shown = f"**{overall}**{seeds.mark(T4, *BASELINES)}" if name else "(given)"
        lines += ["| " + " | ".join(_p(found[base]) for base in BASELINES) + f" | {shown} |", ""]


def method_claims(pairs: walker.Pairs, seeds: walker.Seeds, lines: list[str], readings: walker.Readings) -> None:
    """Retrace lags behind T4; the non-conservative methods underperform one-step TD3 (final score)."""
    rows = []
    if pairs.has(T4, "td3_retrace"):
        values = pairs("final", T4, "td3_retrace")
        claim = walker.reading(*values[1:])
        statement = '"Retrace, a conservative method, lags behind T4" (TD3, final): P(td3_t4 > td3_retrace)'
        readings.add("lags:td3_retrace", statement, claim, *values, seeds.of(T4, "td3_retrace"))
        rows.append(
            f"| Retrace lags behind T4 | P(td3_t4 > td3_retrace) | {_p(values)} | **{claim}**{seeds.mark(T4, 'td3_retrace')} |"
        )
    for method in NON_CONSERVATIVE:
        if not pairs.has(method, ONE_STEP):
            continue
        values = pairs("final", method, ONE_STEP)
        readings.pair("final", method, ONE_STEP, *values, seeds.of(method, ONE_STEP))
        # The claim is that the method is worse: supported when P(method > TD3) lies below 0.5.
        point, low, high = values
        claim = "supported" if high < 0.5 else "contradicted" if low > 0.5 else "undecided"
        statement = f'"Non-conservative methods ... underperform the one-step baseline" for {method}: P({method} > td3)'
        readings.add(f"underperform:{method}", statement, claim, point, low, high, seeds.of(method, ONE_STEP))
        rows.append(
            f"| {method} underperforms one-step TD3 | P({method} > td3) | {_p(values)} | "
            f"**{claim}**{seeds.mark(method, ONE_STEP)} |"
        )
    table(lines, "### Retrace and the non-conservative methods (final)", ["claim", "pair", "value", "reading"], rows)


def backbone_claims(pairs: walker.Pairs, seeds: walker.Seeds, lines: list[str], readings: walker.Readings) -> None:
    """TD3-X against SAC-X per operator, and "T4 fares differently with TD3" against one-step and n_steps=5."""
    present = [(td3, sac) for td3, sac in BACKBONE_PAIRS if pairs.has(td3, sac)]
    if not present:
        return
    lines += ["### The backbones at equal budget: TD3-X against SAC-X", "", "| X | score | P(TD3-X > SAC-X) | reading |"]
    lines.append("|---|---|---|---|")
    for td3, sac in present:
        for score in ("final", "auc"):
            values = pairs(score, td3, sac)
            readings.pair(score, td3, sac, *values, seeds.of(td3, sac))
            lines.append(
                f"| {td3} / {sac} | {score} | {_p(values)} | {walker.comparison(*values[1:])}{seeds.mark(td3, sac)} |"
            )
    lines.append("")
    rows = []
    for score in ("final", "auc"):
        for td3_base, sac_base in DIFFERS_AGAINST:
            if not pairs.has(T4, td3_base, "sac_t4", sac_base):
                continue
            on_td3, on_sac = pairs(score, T4, td3_base), pairs(score, "sac_t4", sac_base)
            td3_reading, sac_reading = walker.comparison(*on_td3[1:]), walker.comparison(*on_sac[1:])
            claim = differs(td3_reading, sac_reading)
            statement = (
                f'"T4 fares differently with TD3" ({score}): P(td3_t4 > {td3_base}) {td3_reading}, '
                f"P(sac_t4 > {sac_base}) {sac_reading}"
            )
            readings.pair(score, "sac_t4", sac_base, *on_sac, seeds.of("sac_t4", sac_base))
            variants = (T4, td3_base, "sac_t4", sac_base)
            nan = float("nan")
            readings.add(f"differs:{score}:{td3_base}", statement, claim, nan, nan, nan, seeds.of(*variants))
            cells = [score, f"T4 > {td3_base} / T4 > {sac_base}", f"{_p(on_td3)} ({td3_reading})"]
            cells += [f"{_p(on_sac)} ({sac_reading})", f"**{claim}**{seeds.mark(*variants)}"]
            rows.append("| " + " | ".join(cells) + " |")
    table(lines, '### "T4 fares differently with TD3"', ["score", "pair", "on TD3", "on SAC", "reading"], rows)


def wall_clock(walls: pd.DataFrame, lines: list[str]) -> None:
    """Each TD3 variant's median run time over one-step TD3's, per machine that ran both (not a claim)."""
    rows = []
    for machine, runs in walls[walls.variant.isin((*BASELINES, T4))].groupby("machine", sort=True):
        reference = runs[runs.variant == ONE_STEP].wall_time_s.to_numpy()
        if not len(reference):
            continue
        for variant in (*BASELINES, T4):
            mine = runs[runs.variant == variant].wall_time_s.to_numpy()
            if len(mine):
                ratio = np.median(mine) / np.median(reference)
                rows.append(f"| {machine} | {variant} | {len(mine)} | {np.median(mine) / 60:.1f} | {ratio:.2f}x |")
    if rows:
        lines += [
            "Wall clock (not read as a claim): median minutes per run and its ratio to one-step TD3's, from "
            "`wall_times.csv`; the README says how the runs shared the machine.",
            "",
            "| machine | variant | runs | median minutes | / TD3 |",
            "|---|---|---|---|---|",
            *rows,
            "",
        ]


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    parser = argparse.ArgumentParser(description=__doc__.strip().splitlines()[0])
    parser.add_argument("--report", type=Path, required=True, help="the folder analyze wrote")
    parser.add_argument("--log-dir", nargs="+", default=[], help="the TD3 runs' log dirs (truncation lengths)")
    parser.add_argument("--preset", default="walker-td3")
    parser.add_argument("--reps", type=int, default=2000)
    parser.add_argument("--warmup", type=int, default=10_000, help="learning_starts: the first interval starts there")
    parser.add_argument("--window", type=int, default=10_000)
    parser.add_argument("--out", type=Path)
    args = parser.parse_args(argv)

    command = "python benchmarks/walker-td3/claims.py " + shlex.join(argv)
    scores = pd.read_csv(args.report / "scores.csv", comment="#")
    found = scores.groupby("variant").seed.nunique().to_dict()
    seeds = walker.Seeds(found, len(get_preset(args.preset).seeds))
    pairs = walker.Pairs(scores, args.reps)
    lines = walker.header("The claims of Figure 7 and the backbone comparison, read by the rules of README.md", command, found)
    readings = walker.Readings()
    t4_claims(pairs, seeds, lines, readings)
    method_claims(pairs, seeds, lines, readings)
    if args.log_dir:
        walker.trace_claim(args.log_dir, args.preset, args.warmup, args.window, seeds, lines, readings)
    backbone_claims(pairs, seeds, lines, readings)
    if (args.report / "wall_times.csv").exists():
        wall_clock(pd.read_csv(args.report / "wall_times.csv", comment="#"), lines)
    walker.finish(lines, readings, args.out, command)
    return 0


if __name__ == "__main__":
    sys.exit(main())
