"""
The readings of the Walker2d-v5 tuning confirmation, by the rules that README.md fixed before its runs
("Confirmation, and how it will be read"), from the ``scores.csv`` of one ``analyze`` over the confirmation runs and
the packaged-configuration runs of ``benchmarks/walker``.

    python benchmarks/walker-tuned/claims.py --report benchmarks/walker-tuned \
        --out benchmarks/walker-tuned/claims.md

The methods, by variant name (options below): T tuned SAC-T4, T0 packaged SAC-T4, N tuned SB3 SAC (its best
``n_steps``), N5 SB3 SAC ``n_steps=5``, P tuned SAC-PQL, P0 packaged SAC-PQL. Every probability of improvement
P(X > Y) is computed here from ``scores.csv`` with the analysis' own function (95% stratified-bootstrap interval,
exact over every resample where the seeds allow, else ``--reps`` resamples with seed 0), on the final score and on the
AUC. A CI is "above" 0.5 when its lower bound is, "below" when its upper bound is. The final score decides; the AUC
readings are given beside them by the same rules.

Beside ``claims.md``, ``claims.csv`` holds every reading by id (what the README's and the notes' claim sentences
cite, ``tests/test_claims.py``): ``<score>:<x>><y>`` for a P(X > Y) (``better``, ``worse`` or ``undecided``) and
``<claim>:<score>`` for a rule (``supported``, ``contradicted``, ``undecided``, or ``nothing to read``): ``rescues``
("tuning rescues T4"), ``loses`` ("T4 loses even when tuned"), ``improves_t4``, ``changes_baseline``,
``improves_pql`` and ``t4_beats_pql``. A method with fewer seeds than ``--seeds`` makes its readings interim.
"""

from __future__ import annotations

import argparse
import csv
import shlex
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd

from sb3_t4.experiments.analysis.scores import probability_of_improvement

SCORES = ("final", "auc")
NAN = float("nan")


@dataclass(frozen=True)
class Methods:
    """The variant name of each method the rules read."""

    tuned_t4: str = "sac_t4_tuned"
    packaged_t4: str = "sac_t4"
    tuned_sac: str = "sac_tuned"
    n5: str = "sac_n5"
    tuned_pql: str = "sac_pql_tuned"
    packaged_pql: str = "sac_pql"


def side(low: float, high: float) -> str:
    """Where a CI of P(X > Y) lies: ``above`` 0.5, ``below`` it, or ``across``."""
    return "above" if low > 0.5 else "below" if high < 0.5 else "across"


def comparison(low: float, high: float) -> str:
    return {"above": "better", "below": "worse", "across": "undecided"}[side(low, high)]


def better_claim(low: float, high: float) -> str:
    """ "X is better than Y": supported above, contradicted below, undecided across."""
    return {"above": "supported", "below": "contradicted", "across": "undecided"}[side(low, high)]


def rescue_readings(t_n: tuple[float, float], t_n5: tuple[float, float]) -> tuple[str, str]:
    """
    ``(tuning rescues T4, T4 loses even when tuned)`` from the CIs of P(T > N) and P(T > N5): the first is supported
    when P(T > N) lies above 0.5 and P(T > N5) is not below it; the second when either lies below 0.5. A claim that is
    not supported is ``undecided`` (the README reads "neither supported" as undecided, with both intervals); the two
    cannot both be supported, and when one is, the other reads ``contradicted``.
    """
    rescues = side(*t_n) == "above" and side(*t_n5) != "below"
    loses = side(*t_n) == "below" or side(*t_n5) == "below"
    if rescues:
        return "supported", "contradicted"
    if loses:
        return "contradicted", "supported"
    return "undecided", "undecided"


class Readings:
    """The rows of ``claims.csv``: ``id -> (statement, reading, value, low, high, seeds)``."""

    COLUMNS = ("id", "statement", "reading", "value", "low", "high", "seeds")

    def __init__(self) -> None:
        self.rows: dict[str, dict[str, object]] = {}

    def add(self, key: str, statement: str, reading: str, value: float, low: float, high: float, seeds: str) -> None:
        self.rows[key] = dict(id=key, statement=statement, reading=reading, value=value, low=low, high=high, seeds=seeds)

    def write(self, path: Path, command: str) -> None:
        with open(path, "w", newline="") as file:
            file.write(f"# command: {command}\n")
            writer = csv.DictWriter(file, fieldnames=self.COLUMNS)
            writer.writeheader()
            for row in self.rows.values():
                writer.writerow({k: ("" if v != v else f"{v:.6g}") if isinstance(v, float) else v for k, v in row.items()})


class Confirmation:
    """The scores of the methods and the pairs the rules read, computed once."""

    def __init__(self, scores: pd.DataFrame, methods: Methods, expected_seeds: int, reps: int) -> None:
        self.scores, self.methods, self.expected, self.reps = scores, methods, expected_seeds, reps
        self.seeds = scores.groupby("variant").seed.nunique().to_dict()
        self.envs = sorted(scores.env.unique())
        self._pairs: dict[tuple[str, str, str], tuple[float, float, float]] = {}

    def has(self, *variants: str) -> bool:
        return all(self.seeds.get(variant, 0) > 0 for variant in variants)

    def matrix(self, variant: str, score: str) -> np.ndarray:
        """``[seeds, envs]`` of one variant's score."""
        table = self.scores[self.scores.variant == variant].pivot(index="seed", columns="env", values=score)
        return table.dropna()[self.envs].to_numpy(dtype=float)

    def pair(self, score: str, x: str, y: str) -> tuple[float, float, float]:
        """P(X > Y) on ``score``: ``(point, low, high)``."""
        key = (score, x, y)
        if key not in self._pairs:
            found = probability_of_improvement({"pair": (self.matrix(x, score), self.matrix(y, score))}, reps=self.reps)
            self._pairs[key] = found["pair"]
        return self._pairs[key]

    def seeds_of(self, *variants: str) -> str:
        return ", ".join(str(self.seeds.get(variant, 0)) for variant in variants)

    def interim(self, *variants: str) -> str:
        fewest = min(self.seeds.get(variant, 0) for variant in variants)
        return f" (interim: {fewest} of {self.expected} seeds)" if fewest < self.expected else ""


def _p(point: float, low: float, high: float) -> str:
    return f"{point:.2f} [{low:.2f}, {high:.2f}]"


def read(confirmation: Confirmation, tuned_n_steps: int | None, readings: Readings) -> list[str]:
    """Every rule on each score, as Markdown sections; the readings are added to ``readings``."""
    return [line for score in SCORES for line in read_score(confirmation, score, tuned_n_steps, readings)]


def read_score(c: Confirmation, score: str, tuned_n_steps: int | None, readings: Readings) -> list[str]:
    """The pairs and the rules on one score, as a Markdown section."""
    m = c.methods
    lines: list[str] = []
    lines += [f"## {'Final score' if score == 'final' else 'AUC'}", ""]
    if score == "final":
        lines += ["The final score decides; the AUC section below reads the same rules.", ""]
    lines += ["| P(X > Y) | seeds | value | reading |", "|---|---|---|---|"]
    pairs = [(m.tuned_t4, m.tuned_sac), (m.tuned_t4, m.n5), (m.tuned_t4, m.packaged_t4)]
    pairs += [(m.tuned_sac, m.n5), (m.tuned_pql, m.packaged_pql), (m.tuned_t4, m.tuned_pql)]
    for x, y in pairs:
        if not c.has(x, y):
            continue
        point, low, high = c.pair(score, x, y)
        readings.add(
            f"{score}:{x}>{y}", f"P({x} > {y}), {score} score", comparison(low, high), point, low, high, c.seeds_of(x, y)
        )
        lines.append(
            f"| P({x} > {y}) | {c.seeds_of(x, y)} | {_p(point, low, high)} | {comparison(low, high)}{c.interim(x, y)} |"
        )
    lines += ["", "| claim | rule | intervals | reading |", "|---|---|---|---|"]

    def claim(key: str, name: str, rule: str, result: str, cited: list[tuple[str, str]]) -> None:
        intervals = "; ".join(f"P({x} > {y}) {_p(*c.pair(score, x, y))}" for x, y in cited)
        values = c.pair(score, *cited[0]) if len(cited) == 1 else (NAN, NAN, NAN)
        variants = [v for pair in cited for v in pair]
        seeds = c.seeds_of(*dict.fromkeys(variants))
        readings.add(f"{key}:{score}", f'"{name}" ({score}): {rule}', result, *values, seeds)
        lines.append(f'| "{name}" | {rule} | {intervals} | **{result}**{c.interim(*variants)} |')

    if c.has(m.tuned_t4, m.tuned_sac, m.n5):
        rescues, loses = rescue_readings(c.pair(score, m.tuned_t4, m.tuned_sac)[1:], c.pair(score, m.tuned_t4, m.n5)[1:])
        cited = [(m.tuned_t4, m.tuned_sac), (m.tuned_t4, m.n5)]
        claim("rescues", "Tuning rescues T4", "P(T > N) above 0.5 and P(T > N5) not below", rescues, cited)
        claim("loses", "T4 loses even when tuned", "P(T > N) or P(T > N5) below 0.5", loses, cited)
    if c.has(m.tuned_t4, m.packaged_t4):
        low_high = c.pair(score, m.tuned_t4, m.packaged_t4)[1:]
        claim(
            "improves_t4",
            "Tuning improves T4",
            "P(T > T0) above 0.5",
            better_claim(*low_high),
            [(m.tuned_t4, m.packaged_t4)],
        )
    if tuned_n_steps == 5:
        readings.add(
            f"changes_baseline:{score}",
            '"Tuning changes the baseline": the best n_steps is 5, N is N5',
            "nothing to read",
            NAN,
            NAN,
            NAN,
            "",
        )
        lines.append('| "Tuning changes the baseline" | best `n_steps` 5: N is N5 | | **nothing to read** |')
    elif c.has(m.tuned_sac, m.n5):
        low_high = c.pair(score, m.tuned_sac, m.n5)[1:]
        claim(
            "changes_baseline",
            "Tuning changes the baseline",
            "P(N > N5) above 0.5",
            better_claim(*low_high),
            [(m.tuned_sac, m.n5)],
        )
    if c.has(m.tuned_pql, m.packaged_pql):
        low_high = c.pair(score, m.tuned_pql, m.packaged_pql)[1:]
        claim(
            "improves_pql",
            "Tuning improves PQL",
            "P(P > P0) above 0.5",
            better_claim(*low_high),
            [(m.tuned_pql, m.packaged_pql)],
        )
    if c.has(m.tuned_t4, m.tuned_pql):
        low_high = c.pair(score, m.tuned_t4, m.tuned_pql)[1:]
        claim(
            "t4_beats_pql",
            "T4 beats PQL when both are tuned",
            "P(T > P) above 0.5",
            better_claim(*low_high),
            [(m.tuned_t4, m.tuned_pql)],
        )
    lines.append("")
    return lines


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    parser = argparse.ArgumentParser(description=__doc__.strip().splitlines()[0])
    parser.add_argument("--report", type=Path, required=True, help="the folder analyze wrote (its scores.csv)")
    parser.add_argument("--tuned-n-steps", type=int, help="the SAC study's best n_steps (5: N is N5, nothing to read)")
    parser.add_argument("--seeds", type=int, default=5, help="seeds per method; fewer make a reading interim")
    parser.add_argument("--reps", type=int, default=2000, help="bootstrap resamples where the CI cannot be exact")
    for field, default in vars(Methods()).items():
        parser.add_argument(f"--{field.replace('_', '-')}", default=default, help=f"variant name (default {default})")
    parser.add_argument("--out", type=Path)
    args = parser.parse_args(argv)

    command = "python benchmarks/walker-tuned/claims.py " + shlex.join(argv)
    methods = Methods(**{field: getattr(args, field) for field in vars(Methods())})
    scores = pd.read_csv(args.report / "scores.csv", comment="#")
    confirmation = Confirmation(scores, methods, args.seeds, args.reps)
    names = ", ".join(
        f"{label} `{getattr(methods, field)}`"
        for field, label in (
            ("tuned_t4", "T"),
            ("packaged_t4", "T0"),
            ("tuned_sac", "N"),
            ("n5", "N5"),
            ("tuned_pql", "P"),
            ("packaged_pql", "P0"),
        )
    )
    lines = [
        "# The confirmation of the tuned configurations, read by the rules of README.md",
        "",
        f"Command: `{command}`",
        "",
        f"Methods: {names}. Seeds: " + ", ".join(f"{v} {n}" for v, n in sorted(confirmation.seeds.items())) + ". A CI is "
        "the 95% stratified-bootstrap interval of P(X > Y); above 0.5 favours X.",
        "",
    ]
    readings = Readings()
    lines += read(confirmation, args.tuned_n_steps, readings)
    if args.out:
        lines += [f"Every reading above, by id: `{args.out.with_suffix('.csv').name}`.", ""]
    text = "\n".join(lines).rstrip("\n") + "\n"
    print(text, end="")
    if args.out:
        args.out.write_text(text)
        readings.write(args.out.with_suffix(".csv"), command)
    return 0


if __name__ == "__main__":
    sys.exit(main())
