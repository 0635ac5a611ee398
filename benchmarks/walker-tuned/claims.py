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
import importlib.util
import shlex
import sys
from dataclasses import dataclass
from pathlib import Path

import pandas as pd

# The walker grid's claim table, pairs and file writing, used as they are.
_SPEC = importlib.util.spec_from_file_location("walker_claims", Path(__file__).resolve().parents[1] / "walker" / "claims.py")
assert _SPEC is not None and _SPEC.loader is not None
walker = importlib.util.module_from_spec(_SPEC)
sys.modules[_SPEC.name] = walker
_SPEC.loader.exec_module(walker)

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


def _p(point: float, low: float, high: float) -> str:
    return f"{point:.2f} [{low:.2f}, {high:.2f}]"


class Seeds(walker.Seeds):
    """The walker grid's seed counts, read from ``scores.csv``."""

    def __init__(self, scores: pd.DataFrame, expected: int) -> None:
        super().__init__(scores.groupby("variant").seed.nunique().to_dict(), expected)


def rules(m: Methods, tuned_n_steps: int | None) -> list[tuple[str, str, str, list[tuple[str, str]]]]:
    """The one-pair rules: ``(id, claim, rule, [(x, y)])``, each read ``supported`` when P(X > Y) lies above 0.5."""
    found = [("improves_t4", "Tuning improves T4", "P(T > T0) above 0.5", [(m.tuned_t4, m.packaged_t4)])]
    if tuned_n_steps != 5:
        found.append(("changes_baseline", "Tuning changes the baseline", "P(N > N5) above 0.5", [(m.tuned_sac, m.n5)]))
    found.append(("improves_pql", "Tuning improves PQL", "P(P > P0) above 0.5", [(m.tuned_pql, m.packaged_pql)]))
    found.append(("t4_beats_pql", "T4 beats PQL when both are tuned", "P(T > P) above 0.5", [(m.tuned_t4, m.tuned_pql)]))
    return found


def read_score(
    pairs: walker.Pairs, seeds: Seeds, m: Methods, score: str, tuned_n_steps: int | None, readings: walker.Readings
) -> list[str]:
    """The pairs and the rules on one score, as a Markdown section; the readings are added to ``readings``."""
    lines = [f"## {'Final score' if score == 'final' else 'AUC'}", ""]
    if score == "final":
        lines += ["The final score decides; the AUC section below reads the same rules.", ""]
    lines += ["| P(X > Y) | seeds | value | reading |", "|---|---|---|---|"]
    compared = [(m.tuned_t4, m.tuned_sac), (m.tuned_t4, m.n5), (m.tuned_t4, m.packaged_t4)]
    compared += [(m.tuned_sac, m.n5), (m.tuned_pql, m.packaged_pql), (m.tuned_t4, m.tuned_pql)]
    for x, y in compared:
        if pairs.has(x, y):
            point, low, high = pairs(score, x, y)
            readings.pair(score, x, y, point, low, high, seeds.of(x, y))
            reading = walker.comparison(low, high)
            lines.append(f"| P({x} > {y}) | {seeds.of(x, y)} | {_p(point, low, high)} | {reading}{seeds.mark(x, y)} |")
    lines += ["", "| claim | rule | intervals | reading |", "|---|---|---|---|"]

    def claim(key: str, name: str, rule: str, result: str, cited: list[tuple[str, str]]) -> None:
        intervals = "; ".join(f"P({x} > {y}) {_p(*pairs(score, x, y))}" for x, y in cited)
        values = pairs(score, *cited[0]) if len(cited) == 1 else (NAN, NAN, NAN)
        variants = list(dict.fromkeys(v for pair in cited for v in pair))
        readings.add(f"{key}:{score}", f'"{name}" ({score}): {rule}', result, *values, seeds.of(*variants))
        lines.append(f'| "{name}" | {rule} | {intervals} | **{result}**{seeds.mark(*variants)} |')

    if pairs.has(m.tuned_t4, m.tuned_sac, m.n5):
        cited = [(m.tuned_t4, m.tuned_sac), (m.tuned_t4, m.n5)]
        rescues, loses = rescue_readings(*(pairs(score, x, y)[1:] for x, y in cited))
        claim("rescues", "Tuning rescues T4", "P(T > N) above 0.5 and P(T > N5) not below", rescues, cited)
        claim("loses", "T4 loses even when tuned", "P(T > N) or P(T > N5) below 0.5", loses, cited)
    for key, name, rule, cited in rules(m, tuned_n_steps):
        if pairs.has(*cited[0]):
            claim(key, name, rule, walker.reading(*pairs(score, *cited[0])[1:]), cited)
    if tuned_n_steps == 5:
        statement = '"Tuning changes the baseline": the best n_steps is 5, N is N5'
        readings.add(f"changes_baseline:{score}", statement, "nothing to read", NAN, NAN, NAN, "")
        lines.append('| "Tuning changes the baseline" | best `n_steps` 5: N is N5 | | **nothing to read** |')
    return [*lines, ""]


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
    seeds, pairs = Seeds(scores, args.seeds), walker.Pairs(scores, args.reps)
    lines = walker.header("The confirmation of the tuned configurations, read by the rules of README.md", command, seeds.found)
    names = (
        ("tuned_t4", "T"),
        ("packaged_t4", "T0"),
        ("tuned_sac", "N"),
        ("n5", "N5"),
        ("tuned_pql", "P"),
        ("packaged_pql", "P0"),
    )
    lines += ["Methods: " + ", ".join(f"{label} `{getattr(methods, field)}`" for field, label in names) + ".", ""]
    readings = walker.Readings()
    for score in SCORES:
        lines += read_score(pairs, seeds, methods, score, args.tuned_n_steps, readings)
    walker.finish(lines, readings, args.out, command)
    return 0


if __name__ == "__main__":
    sys.exit(main())
