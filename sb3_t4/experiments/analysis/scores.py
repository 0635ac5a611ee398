"""
Scores of one run (final, AUC, early budgets) and their aggregates over runs and tasks: IQM, median, mean and
optimality gap (rliable's metrics) with rliable's stratified-bootstrap interval estimates, the probability of
improvement, bootstrap means.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any

import numpy as np

from sb3_t4.experiments.analysis.loading import Run

__all__ = [
    "SCORES",
    "STATISTICS",
    "aggregate_scores",
    "auc",
    "bootstrap_mean_ci",
    "early_budget",
    "early_score",
    "probability_of_improvement",
    "run_scores",
    "score_matrix",
    "stratified_bootstrap_ci",
]

SCORES = ("final", "auc", "early_25", "early_50")
STATISTICS = ("IQM", "Median", "Mean", "Optimality gap")


# ---------------------------------------------------------------------------------- scores of one run


def auc(timesteps: np.ndarray, scores: np.ndarray) -> float:
    """Trapezoid area under ``scores`` over ``timesteps`` divided by the span of ``timesteps`` (one point: itself)."""
    timesteps, scores = np.asarray(timesteps, dtype=float), np.asarray(scores, dtype=float)
    if len(timesteps) == 1:
        return float(scores[0])
    area = float(np.sum((scores[1:] + scores[:-1]) / 2 * np.diff(timesteps)))
    return area / float(timesteps[-1] - timesteps[0])


def early_score(timesteps: np.ndarray, scores: np.ndarray, budget: float) -> float:
    """The score of the last evaluation at or before ``budget`` steps (the first evaluation if none is)."""
    index = np.searchsorted(np.asarray(timesteps), budget, side="right") - 1
    return float(np.asarray(scores)[max(int(index), 0)])


def early_budget(steps: int, eval_timesteps: np.ndarray, fraction: float) -> int:
    """The evaluation step used as the ``fraction`` budget of a run of ``steps`` steps."""
    index = max(int(np.searchsorted(eval_timesteps, fraction * steps, side="right")) - 1, 0)
    return int(eval_timesteps[index])


def run_scores(run: Run, random: float, expert: float) -> dict[str, float]:
    normalised = (run.returns - random) / (expert - random)
    steps = int(run.record["steps"])
    return {
        "final_return": float(run.returns[-1]),
        "final": float(normalised[-1]),
        "auc": auc(run.timesteps, normalised),
        "early_25": early_score(run.timesteps, normalised, early_budget(steps, run.timesteps, 0.25)),
        "early_50": early_score(run.timesteps, normalised, early_budget(steps, run.timesteps, 0.5)),
    }


# ---------------------------------------------------------------------------------- aggregates (rliable)


def score_matrix(
    table: dict[tuple[str, str, int], dict[str, float]], variant: str, envs: Sequence[str], score: str
) -> tuple[np.ndarray, list[int]]:
    """
    ``[n_runs, n_tasks]`` scores of a variant on ``envs`` over the seeds it finished on *every* env (rliable's
    stratified bootstrap wants the same runs per task); returns the matrix and those seeds.
    """
    seeds = sorted(set.intersection(*({s for (v, e, s) in table if v == variant and e == env} for env in envs)))
    matrix = np.array([[table[(variant, env, seed)][score] for env in envs] for seed in seeds], dtype=float)
    return matrix.reshape(len(seeds), len(envs)), seeds


def _statistic_functions() -> dict[str, Callable[[np.ndarray], float]]:
    from rliable import metrics

    return {
        "IQM": metrics.aggregate_iqm,
        "Median": metrics.aggregate_median,
        "Mean": metrics.aggregate_mean,
        "Optimality gap": metrics.aggregate_optimality_gap,
    }


def stratified_bootstrap_ci(
    func: Callable[..., Any], *matrices: np.ndarray, reps: int = 2000, seed: int = 0, size: float = 0.95
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """
    ``func(*matrices)`` and its percentile CI under rliable's stratified bootstrap (Agarwal et al., 2021), computed by
    ``rliable.library.get_interval_estimates``: each replicate resamples, with replacement and independently for
    every matrix and every task (column), the runs (rows) of that task (``StratifiedBootstrap`` for one matrix,
    ``StratifiedIndependentBootstrap`` for several). One run per task: every replicate equals the data, so the CI is
    the point.

    rliable draws its resamples from NumPy's global generator (not from its ``random_state`` argument), so the
    global generator is seeded with ``seed`` for the call and restored afterwards: the same data and seed give the
    same interval, and the caller's random state is left as it was.

    :param matrices: ``[n_runs, n_tasks, ...]`` arrays (the number of runs may differ between matrices)
    :return: point (``func`` of the data), lower and upper bounds
    """
    from rliable import library

    scores = matrices[0] if len(matrices) == 1 else list(matrices)
    state = np.random.get_state()
    np.random.seed(seed)
    try:
        points, intervals = library.get_interval_estimates(
            {"x": scores}, func, method="percentile", reps=reps, confidence_interval_size=size
        )
    finally:
        np.random.set_state(state)
    point = np.asarray(points["x"], dtype=float)
    interval = np.asarray(intervals["x"], dtype=float).reshape(2, *point.shape)  # [low; high]
    return point, interval[0], interval[1]


def aggregate_scores(
    score_dict: dict[str, np.ndarray], reps: int = 2000, seed: int = 0
) -> dict[str, dict[str, tuple[float, float, float]]]:
    """
    IQM, median, mean and optimality gap (gamma = 1) of ``[n_runs, n_tasks]`` normalised scores per variant
    (``rliable.metrics``), with 95% stratified-bootstrap percentile CIs (:func:`stratified_bootstrap_ci`).

    :return: ``variant -> statistic -> (point, low, high)``
    """
    functions = _statistic_functions()

    def aggregate(scores: np.ndarray) -> np.ndarray:
        return np.array([functions[name](scores) for name in STATISTICS])

    found = {}
    for variant, scores in score_dict.items():
        point, low, high = stratified_bootstrap_ci(aggregate, scores, reps=reps, seed=seed)
        found[variant] = {name: (float(point[i]), float(low[i]), float(high[i])) for i, name in enumerate(STATISTICS)}
    return found


def probability_of_improvement(
    pairs: dict[str, tuple[np.ndarray, np.ndarray]], reps: int = 2000, seed: int = 0
) -> dict[str, tuple[float, float, float]]:
    """
    ``P(X > Y)`` (``rliable.metrics.probability_of_improvement``: the mean over tasks of the Mann-Whitney statistic,
    ties counted 1/2) of each pair of ``[n_runs, n_tasks]`` score matrices, with 95% stratified independent-bootstrap
    CIs.

    :return: ``name -> (point, low, high)``
    """
    from rliable import metrics

    found = {}
    for name, (x, y) in pairs.items():
        point, low, high = stratified_bootstrap_ci(metrics.probability_of_improvement, x, y, reps=reps, seed=seed)
        found[name] = (float(point), float(low), float(high))
    return found


def bootstrap_mean_ci(values: np.ndarray, reps: int = 2000, seed: int = 0, axis: int = 0) -> tuple[Any, Any, Any]:
    """Mean over ``axis`` and its 95% percentile-bootstrap CI (resampling along ``axis``); one sample: a point CI."""
    values = np.asarray(values, dtype=float)
    mean = values.mean(axis=axis)
    n = values.shape[axis]
    if n < 2:
        return mean, mean, mean
    rng = np.random.default_rng(seed)
    indices = rng.integers(0, n, size=(reps, n))
    resampled = np.take(values, indices, axis=axis).mean(axis=axis + 1)  # [reps, ...] when axis=0
    low, high = np.percentile(resampled, [2.5, 97.5], axis=0)
    return mean, low, high
