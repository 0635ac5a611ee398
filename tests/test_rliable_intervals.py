"""
The analysis' interval estimates are rliable's own (``rliable.library.get_interval_estimates``), and the committed
report's numbers do not move beyond the bootstrap's Monte-Carlo noise when they replace the hand-written stratified
bootstrap that wrote them.

The check, on the per-run scores of ``benchmarks/quick/`` (``scores.csv``: 7 variants x 2 tasks x 3 seeds) against
the intervals that report holds (``aggregates.csv``, ``probability_of_improvement.csv``; written by 0.1.0's
hand-written bootstrap with ``--reps 5000``): both implementations estimate the 2.5% and 97.5% quantiles of one
bootstrap distribution from a finite number of resamples ``R``. A bound ``b`` estimated that way sits in that
distribution at a level ``F(b)`` within ``q +- sqrt(q (1 - q) / R)`` (one standard error of a sample quantile's
level). The distribution itself is estimated here from ``R_REF`` vectorised resamples, so a bound passes when the
levels it occupies in the reference, ``[F(b-), F(b)]`` (an interval: with 3 runs per task the bootstrap distribution
has atoms), come within ``Z = 4`` standard errors, ``sqrt(q (1 - q) (1 / R + 1 / R_REF))``, of ``q``. The point
estimates do not depend on the bootstrap and must agree to the CSV's 8 significant digits.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from rliable import metrics

from sb3_t4.experiments import analysis

QUICK = Path(__file__).resolve().parents[1] / "benchmarks" / "quick"
ENVS = ["InvertedPendulum-v5", "Pendulum-v1"]  # the report's column order (sorted; resampling is per column anyway)
R_REF = 100_000
Z = 4.0
TAIL = 0.025


def quick_matrices(score: str) -> dict[str, np.ndarray]:
    """``variant -> [3 seeds, 2 tasks]`` of one score, as the report built them."""
    table = pd.read_csv(QUICK / "scores.csv", comment="#")
    matrices = {}
    for variant, rows in table.groupby("variant"):
        pivot = rows.pivot(index="seed", columns="env", values=score)[ENVS]
        matrices[variant] = pivot.to_numpy(dtype=float)
    return matrices


def resample(matrix: np.ndarray, reps: int, rng: np.random.Generator) -> np.ndarray:
    """``[reps, n_runs, n_tasks]`` stratified resamples: the runs of each task drawn with replacement."""
    n_runs, n_tasks = matrix.shape
    rows = rng.integers(0, n_runs, size=(reps, n_runs, n_tasks))
    return np.take_along_axis(np.broadcast_to(matrix, (reps, n_runs, n_tasks)), rows, axis=1)


def aggregates_of(x: np.ndarray) -> dict[str, np.ndarray]:
    """rliable's four aggregates of ``[reps, n_runs, n_tasks]`` resamples, vectorised over ``reps``."""
    from scipy import stats

    flat = x.reshape(len(x), -1)
    return {
        "IQM": stats.trim_mean(flat, 0.25, axis=1),
        "Median": np.median(x.mean(axis=1), axis=1),
        "Mean": flat.mean(axis=1),
        "Optimality gap": np.maximum(1.0 - flat, 0.0).mean(axis=1),
    }


def poi_of(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """rliable's probability of improvement of ``[reps, n, T]`` over ``[reps, m, T]`` resamples (ties count 1/2)."""
    greater = (x[:, :, None, :] > y[:, None, :, :]).mean(axis=(1, 2))
    ties = (x[:, :, None, :] == y[:, None, :, :]).mean(axis=(1, 2))
    return (greater + 0.5 * ties).mean(axis=1)


def assert_bound_within_noise(reference: np.ndarray, bound: float, q: float, reps: int, what: str) -> None:
    """``bound`` is a ``reps``-resample estimate of the ``q`` quantile of the distribution ``reference`` samples."""
    tolerance = Z * np.sqrt(q * (1 - q) * (1 / reps + 1 / len(reference)))
    scale = max(1e-9, 1e-7 * abs(bound))  # the CSV's 8 significant digits
    below, at_or_below = np.mean(reference < bound - scale), np.mean(reference <= bound + scale)
    assert below <= q + tolerance and at_or_below >= q - tolerance, (
        f"{what}: bound {bound:.6g} sits at levels [{below:.4f}, {at_or_below:.4f}] of the bootstrap distribution, "
        f"more than {Z} standard errors ({tolerance:.4f}) from {q}"
    )


def test_rliable_intervals_of_a_scalar_and_several_matrices():
    scores = np.array([[0.0, 1.0], [0.0, 1.0], [0.0, 1.0]])
    assert analysis.stratified_bootstrap_ci(lambda x: x[:, 1].mean(), scores, reps=100) == (1.0, 1.0, 1.0)
    x, y = np.array([[0.9, 0.8], [0.7, 0.6]]), np.array([[0.1, 0.2], [0.3, 0.4], [0.5, 0.6]])
    point, low, high = analysis.stratified_bootstrap_ci(metrics.probability_of_improvement, x, y, reps=200)
    assert point == pytest.approx(metrics.probability_of_improvement(x, y)) and 0.5 <= low <= point <= high <= 1.0


def test_intervals_are_seeded_and_leave_numpys_global_generator_alone():
    scores = np.random.default_rng(0).random((4, 3))
    np.random.seed(123)
    before = np.random.get_state()[1].copy()
    first = analysis.stratified_bootstrap_ci(np.mean, scores, reps=300, seed=7)
    assert np.array_equal(np.random.get_state()[1], before)
    assert analysis.stratified_bootstrap_ci(np.mean, scores, reps=300, seed=7) == first
    assert analysis.stratified_bootstrap_ci(np.mean, scores, reps=300, seed=8) != first


@pytest.mark.parametrize("score", ["final", "auc"])
def test_quick_report_aggregates_unchanged_within_bootstrap_noise(score):
    committed = pd.read_csv(QUICK / "aggregates.csv", comment="#")
    committed = committed[committed.score == score].set_index(["variant", "statistic"])
    rng = np.random.default_rng(0)
    reps = 1000
    for variant, matrix in quick_matrices(score).items():
        reference = aggregates_of(resample(matrix, R_REF, rng))
        found = analysis.aggregate_scores({variant: matrix}, reps=reps)[variant]
        for statistic, (point, low, high) in found.items():
            old = committed.loc[(variant, statistic)]
            assert point == pytest.approx(old.point, rel=1e-6, abs=1e-7), (variant, statistic)
            for name, bound, q in (("low", low, TAIL), ("high", high, 1 - TAIL)):
                what = f"{score} {variant} {statistic} {name}"
                assert_bound_within_noise(reference[statistic], bound, q, reps, f"{what} (rliable)")
                assert_bound_within_noise(reference[statistic], float(old[f"ci_{name}"]), q, 5000, f"{what} (committed)")


def test_quick_report_probability_of_improvement_unchanged_within_bootstrap_noise():
    committed = pd.read_csv(QUICK / "probability_of_improvement.csv", comment="#")
    committed = committed[committed.score == "final"].set_index(["x", "y"])
    matrices = quick_matrices("final")
    names = [("sac_t4", "sac"), ("sac_t4", "sac_pql"), ("sac_t4_coupling", "sac")]
    pairs = {(x, y): (matrices[x], matrices[y]) for x, y in names}
    rng = np.random.default_rng(1)
    reps = 500
    found = analysis.probability_of_improvement({f"{x} > {y}": pair for (x, y), pair in pairs.items()}, reps=reps)
    for (x, y), (a, b) in pairs.items():
        reference = poi_of(resample(a, R_REF // 4, rng), resample(b, R_REF // 4, rng))
        point, low, high = found[f"{x} > {y}"]
        old = committed.loc[(x, y)]
        assert point == pytest.approx(old.p_x_better, rel=1e-6), (x, y)
        for name, bound, q in (("low", low, TAIL), ("high", high, 1 - TAIL)):
            assert_bound_within_noise(reference, bound, q, reps, f"P({x} > {y}) {name} (rliable)")
            assert_bound_within_noise(reference, float(old[f"ci_{name}"]), q, 5000, f"P({x} > {y}) {name} (committed)")
