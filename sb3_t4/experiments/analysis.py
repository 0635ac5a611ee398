"""
Analysis of benchmark logs (any subset of finished runs): learning curves, normalised scores, IQM with stratified-
bootstrap CIs (rliable), optimality gap, probability of improvement, AUC and early-budget scores, T4's truncation
length over training and the cap-length ablation; written as ``report.md``, one CSV per table or figure and PNGs.

Inputs, per finished run (a folder with ``done.json``, see :mod:`sb3_t4.experiments.runner`): RL Zoo's
``evaluations.npz`` (the evaluation returns), its saved ``config.yml`` (operator and cap length) and the TensorBoard
events (``train/trace_length``, ``train/trace_coef``, ``train/disagreement``).

Scores of a run (normalised with :mod:`sb3_t4.experiments.references`):

- ``final``: the mean return of the last evaluation;
- ``auc``: the normalised area under the learning curve, the trapezoid integral of the normalised evaluation returns
  over the evaluation steps divided by their span (a time-averaged normalised score; 1 = expert all along);
- ``early_25`` / ``early_50``: the normalised return of the last evaluation at or before 25% / 50% of the run's budget.

CSV files start with ``#`` lines (the stamp): read them with ``pandas.read_csv(path, comment="#")``.
"""

from __future__ import annotations

import dataclasses
import json
import math
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from sb3_t4.experiments.references import measure_random, reference_for
from sb3_t4.experiments.runner import DONE, hardware, versions

__all__ = [
    "Run",
    "aggregate_scores",
    "analyze",
    "auc",
    "bootstrap_mean_ci",
    "early_score",
    "load_runs",
    "probability_of_improvement",
    "score_matrix",
    "stratified_bootstrap_ci",
]

SCORES = ("final", "auc", "early_25", "early_50")
STATISTICS = ("IQM", "Median", "Mean", "Optimality gap")
TRACE_TAGS = ("train/trace_length", "train/trace_coef", "train/disagreement")


@dataclasses.dataclass
class Run:
    """One finished run: its record (``done.json``), evaluations and logged trace scalars."""

    folder: Path
    record: dict[str, Any]
    timesteps: np.ndarray  # [n_evals]
    returns: np.ndarray  # [n_evals], mean over the evaluation episodes
    config: dict[str, Any]
    scalars: dict[str, tuple[np.ndarray, np.ndarray]]  # tag -> (steps [n], values [n])

    @property
    def variant(self) -> str:
        return self.record["variant"]

    @property
    def env(self) -> str:
        return self.record["env"]

    @property
    def seed(self) -> int:
        return int(self.record["seed"])

    @property
    def label(self) -> str:
        return self.record.get("label") or self.variant

    @property
    def operator(self) -> str:
        """The critic target: the multi-step operator, ``sb3_nstep`` (SB3's own ``n_steps>1``) or ``one_step``."""
        if "operator" in self.config:
            return str(self.config["operator"])
        return "sb3_nstep" if int(self.config.get("n_steps", 1)) > 1 else "one_step"

    @property
    def cap_length(self) -> int:
        if "operator" in self.config:
            return int(self.config.get("cap_length", 5))
        return int(self.config.get("n_steps", 1))

    @property
    def backbone(self) -> str:
        return self.record["algo"].split("_")[0]


def _read_config(path: Path) -> dict[str, Any]:
    import yaml

    if not path.is_file():
        return {}
    with open(path) as file:
        loaded = yaml.load(file, Loader=yaml.UnsafeLoader)  # the zoo saves an OrderedDict
    return dict(loaded or {})


def _read_scalars(folder: Path, tags: Sequence[str] = TRACE_TAGS) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    files = sorted(folder.glob("tb/**/events.out.tfevents.*"))
    if not files:
        return {}
    try:
        from tensorboard.backend.event_processing.event_accumulator import EventAccumulator
    except ImportError:  # pragma: no cover - tensorboard is in the zoo extra
        return {}
    found: dict[str, tuple[np.ndarray, np.ndarray]] = {}
    for path in files:
        accumulator = EventAccumulator(str(path), size_guidance={"scalars": 0})
        accumulator.Reload()
        for tag in tags:
            if tag in accumulator.Tags().get("scalars", []):
                events = accumulator.Scalars(tag)
                steps = np.array([event.step for event in events], dtype=np.int64)
                values = np.array([event.value for event in events], dtype=float)
                if tag in found:
                    steps, values = np.concatenate([found[tag][0], steps]), np.concatenate([found[tag][1], values])
                found[tag] = (steps, values)
    return found


def load_runs(log_dir: str | Path, preset: str | None = None, read_scalars: bool = True) -> list[Run]:
    """Every finished run under ``log_dir`` (searched recursively for ``done.json``), optionally of one preset."""
    runs = []
    for done in sorted(Path(log_dir).rglob(DONE)):
        with open(done) as file:
            record = json.load(file)
        if preset is not None and record.get("preset") != preset:
            continue
        folder = done.parent
        candidates = list(folder.glob(f"zoo/*/{record['env']}_*/evaluations.npz"))
        if not candidates:
            continue
        evaluations = np.load(candidates[0])
        zoo_run = candidates[0].parent
        runs.append(
            Run(
                folder=folder,
                record=record,
                timesteps=np.asarray(evaluations["timesteps"], dtype=np.int64),
                returns=np.asarray(evaluations["results"], dtype=float).mean(axis=1),
                config=_read_config(zoo_run / record["env"] / "config.yml"),
                scalars=_read_scalars(folder) if read_scalars else {},
            )
        )
    return runs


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
    ``func(*matrices)`` and its percentile CI under the stratified bootstrap of rliable (Agarwal et al., 2021):
    each replicate resamples, with replacement and independently for every matrix and every task (column), the
    runs (rows) of that task. One run per task: every replicate equals the data, so the CI is the point.

    Equivalent to ``rliable.library.get_interval_estimates(..., method="percentile")`` (``StratifiedBootstrap`` for
    one matrix, ``StratifiedIndependentBootstrap`` for several). Written here because rliable 1.2's ``library`` needs
    ``arch``, and neither arch 7 (import fails with pandas 3) nor arch 8 (no ``random_state`` argument) works with it.

    :param matrices: ``[n_runs, n_tasks, ...]`` arrays (the number of runs may differ between matrices)
    :return: point (``func`` of the data), lower and upper bounds
    """
    rng = np.random.default_rng(seed)
    point = np.asarray(func(*matrices), dtype=float)
    replicates = np.empty((reps, *point.shape))
    for r in range(reps):
        resampled = []
        for matrix in matrices:
            n_runs, n_tasks = matrix.shape[:2]
            rows = rng.integers(0, n_runs, size=(n_runs, n_tasks))
            resampled.append(np.take_along_axis(matrix, rows.reshape(n_runs, n_tasks, *([1] * (matrix.ndim - 2))), axis=0))
        replicates[r] = func(*resampled)
    tail = 100 * (1 - size) / 2
    low, high = np.percentile(replicates, [tail, 100 - tail], axis=0)
    return point, low, high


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


# ---------------------------------------------------------------------------------- output helpers


class _Writer:
    """Writes CSVs and PNGs under ``out``, each stamped with the command, versions and hardware."""

    def __init__(self, out: Path, command: str):
        self.out = out
        out.mkdir(parents=True, exist_ok=True)
        self.versions = versions()
        self.hardware = hardware()
        self.command = command
        self.date = time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime())
        self.files: list[str] = []

    @property
    def stamp_lines(self) -> list[str]:
        return [
            f"command: {self.command}",
            "versions: " + ", ".join(f"{key} {value}" for key, value in self.versions.items()),
            f"hardware: {self.hardware}; written {self.date}",
        ]

    def csv(self, name: str, rows: list[dict[str, Any]], columns: Sequence[str] | None = None) -> None:
        import csv

        columns = list(columns or (rows[0].keys() if rows else []))
        with open(self.out / name, "w", newline="") as file:
            for line in self.stamp_lines:
                file.write(f"# {line}\n")
            writer = csv.DictWriter(file, fieldnames=columns, extrasaction="ignore")
            writer.writeheader()
            for row in rows:
                writer.writerow({key: _round(value) for key, value in row.items()})
        self.files.append(name)

    def png(self, figure: Any, name: str) -> None:
        import matplotlib.pyplot as plt

        figure.text(0.005, 0.003, "\n".join(self.stamp_lines), fontsize=5.5, color="0.35", va="bottom", ha="left")
        figure.savefig(self.out / name, dpi=90)
        plt.close(figure)
        self.files.append(name)


def _round(value: Any) -> Any:
    if isinstance(value, float | np.floating):
        return float(f"{float(value):.8g}") if math.isfinite(value) else value
    return value


def _fmt(point: float, low: float | None = None, high: float | None = None, digits: int = 2) -> str:
    if low is None:
        return f"{point:.{digits}f}"
    return f"{point:.{digits}f} [{low:.{digits}f}, {high:.{digits}f}]"


def _markdown_table(header: Sequence[str], rows: Sequence[Sequence[Any]]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    lines += ["| " + " | ".join(str(cell) for cell in row) + " |" for row in rows]
    return "\n".join(lines)


def _colours(names: Sequence[str]) -> dict[str, Any]:
    import matplotlib.pyplot as plt

    cmap = plt.get_cmap("tab10")
    return {name: cmap(i % 10) for i, name in enumerate(names)}


def _binned(runs: list[Run], tag: str, width: int) -> tuple[np.ndarray, np.ndarray]:
    """Per-run means of a scalar in ``width``-step bins; ``(bin_ends [n_bins], values [n_runs, n_bins])`` (NaN: none)."""
    max_step = max(int(run.record["steps"]) for run in runs)
    edges = np.arange(0, max_step + width, width)
    values = np.full((len(runs), len(edges) - 1), np.nan)
    for i, run in enumerate(runs):
        if tag not in run.scalars:
            continue
        steps, data = run.scalars[tag]
        which = np.clip(np.searchsorted(edges, steps, side="left") - 1, 0, len(edges) - 2)
        for b in np.unique(which):
            values[i, b] = data[which == b].mean()
    return edges[1:], values


# ---------------------------------------------------------------------------------- the report


def analyze(
    log_dir: str | Path,
    out: str | Path,
    preset: str | None = None,
    reps: int = 2000,
    random_episodes: int = 100,
    command: str = "",
    title: str | None = None,
    random_scores: dict[str, float] | None = None,
    notes: str | None = None,
) -> dict[str, Any]:
    """
    Read every finished run under ``log_dir`` and write ``report.md``, CSVs and PNGs into ``out``.

    :param random_scores: random returns of tasks outside Table 4 (default: measured, ``random_episodes`` episodes)
    :param notes: Markdown inserted after the stamp (e.g. a reading of the numbers)
    :return: the numbers of the report (``{"aggregates", "poi", "scores", "references", ...}``)
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out = Path(out)
    writer = _Writer(out, command or f"sb3_t4.experiments.analysis.analyze({str(log_dir)!r}, {str(out)!r})")
    runs = load_runs(log_dir, preset)
    report: list[str] = [f"# {title or 'Benchmark report'}", ""]
    report += [f"- {line}" for line in writer.stamp_lines]
    if notes:
        report += ["", notes.strip()]
    result: dict[str, Any] = {"runs": len(runs)}
    if not runs:
        report += ["", f"No finished runs under `{log_dir}`."]
        (out / "report.md").write_text("\n".join(report) + "\n")
        return result

    variants = _ordered_variants(runs)
    labels = {run.variant: run.label for run in runs}
    envs = list(dict.fromkeys(run.env for run in runs))
    colours = _colours(variants)
    presets = sorted({run.record["preset"] for run in runs})

    # ------------------------------------------------------------ runs found
    report += ["", "## Runs", ""]
    report += [
        f"Finished runs found under `{log_dir}`: **{len(runs)}** (presets: {', '.join(presets)}). "
        "Each is one `python -m rl_zoo3.train` process (single-threaded torch) with the zoo's YAML of its algorithm "
        "(for one-step `sac`/`td3`: sb3_t4's `sac_t4`/`td3_t4` entry without the trace keys), the budget of the preset "
        "and the variant's `-params`. Scores are the mean return of the deterministic policy over the evaluation "
        "episodes of RL Zoo's `EvalCallback` (`evaluations.npz`).",
        "",
    ]
    count_rows = []
    for variant in variants:
        row: list[Any] = [f"`{variant}`", labels[variant]]
        for env in envs:
            seeds = sorted(run.seed for run in runs if run.variant == variant and run.env == env)
            row.append(f"{len(seeds)} ({', '.join(map(str, seeds))})" if seeds else "0")
        example = next(run for run in runs if run.variant == variant)
        row.append(f"`{example.operator}` K={example.cap_length}")
        count_rows.append(row)
    report.append(_markdown_table(["variant", "label", *[f"{env} seeds" for env in envs], "critic target"], count_rows))
    budgets = []
    for env in envs:
        run = next(run for run in runs if run.env == env)
        wall = [r.record["wall_time_s"] for r in runs if r.env == env and "wall_time_s" in r.record]
        budgets.append(
            [
                env,
                run.record["steps"],
                run.record["eval_freq"],
                run.record["eval_episodes"],
                f"{np.mean(wall):.0f}" if wall else "-",
                f"`{run.record.get('command', '')}`",
            ]
        )
    report += [
        "",
        _markdown_table(["env", "steps", "eval every", "eval episodes", "mean wall s/run", "example command"], budgets),
    ]
    train_versions = {json.dumps(run.record.get("versions", {}), sort_keys=True) for run in runs}
    train_hardware = {run.record.get("hardware", "?") for run in runs}
    report += [
        "",
        "Training versions: " + "; ".join(", ".join(f"{k} {v}" for k, v in json.loads(t).items()) for t in train_versions),
        "",
        "Training hardware: " + "; ".join(sorted(train_hardware)),
    ]

    # ------------------------------------------------------------ references
    references: dict[str, dict[str, Any]] = {}
    for env in envs:
        reference = reference_for(env)
        if reference is None:
            continue
        random, random_std, random_source = reference.random, None, reference.random_source
        if random is None:
            if random_scores and env in random_scores:
                random, random_source = random_scores[env], "given"
            else:
                random, random_std = measure_random(env, episodes=random_episodes)
                random_source = f"measured: uniform-random policy, {random_episodes} episodes (seeds 0..{random_episodes - 1})"
        references[env] = {
            "env": env,
            "random": random,
            "random_std": random_std,
            "random_source": random_source,
            "expert": reference.expert,
            "expert_source": reference.expert_source,
        }
    writer.csv(
        "references.csv",
        list(references.values()),
        ["env", "random", "random_std", "random_source", "expert", "expert_source"],
    )
    result["references"] = references
    report += ["", "## Reference scores (min-max normalisation)", ""]
    report.append(
        _markdown_table(
            ["env", "random", "random source", "expert", "expert source"],
            [
                [
                    r["env"],
                    _fmt(r["random"]) + (f" (std {r['random_std']:.1f})" if r["random_std"] is not None else ""),
                    r["random_source"],
                    _fmt(r["expert"]),
                    r["expert_source"],
                ]
                for r in references.values()
            ],
        )
    )
    report += [
        "",
        "MuJoCo references are the paper's Table 4: D4RL's values, which D4RL set on the **-v2** tasks, applied here "
        "unchanged to -v5; Humanoid uses Table 4's Minari row (random 78.85, expert 9024.95). Pendulum-v1's expert "
        "is RL Zoo's benchmark of its SAC agent, InvertedPendulum-v5's the maximum return; their random scores are "
        "measured. A normalised score of 1 is expert level; Pendulum's expert is itself a SAC agent, so scores "
        "slightly above 1 are expected there.",
    ]
    missing = [env for env in envs if env not in references]
    if missing:
        report += ["", f"No reference for {missing}: left out of the normalised aggregates."]
    norm_envs = [env for env in envs if env in references]

    # ------------------------------------------------------------ per-run scores and curves
    table: dict[tuple[str, str, int], dict[str, float]] = {}
    score_rows, curve_rows = [], []
    for run in runs:
        if run.env not in references:
            continue
        ref = references[run.env]
        scores = run_scores(run, ref["random"], ref["expert"])
        table[(run.variant, run.env, run.seed)] = scores
        steps = int(run.record["steps"])
        score_rows.append(
            {
                "variant": run.variant,
                "env": run.env,
                "seed": run.seed,
                **scores,
                "early_25_step": early_budget(steps, run.timesteps, 0.25),
                "early_50_step": early_budget(steps, run.timesteps, 0.5),
            }
        )
        for t, value in zip(run.timesteps, run.returns, strict=False):
            curve_rows.append(
                {
                    "variant": run.variant,
                    "env": run.env,
                    "seed": run.seed,
                    "timestep": int(t),
                    "return": value,
                    "normalised": (value - ref["random"]) / (ref["expert"] - ref["random"]),
                }
            )
    writer.csv("scores.csv", score_rows)
    writer.csv("eval_returns.csv", curve_rows)
    result["scores"] = table

    # ------------------------------------------------------------ learning curves per env
    curve_stats = []
    figure, axes = plt.subplots(1, len(envs), figsize=(max(6.5, 5.2 * len(envs)), 4.4), squeeze=False)
    for ax, env in zip(axes[0], envs, strict=False):
        for variant in variants:
            group = [run for run in runs if run.env == env and run.variant == variant]
            if not group:
                continue
            length = min(len(run.timesteps) for run in group)
            steps = group[0].timesteps[:length]
            data = np.stack([run.returns[:length] for run in group])
            mean, low, high = bootstrap_mean_ci(data, reps=reps)
            for t, m, lo, hi in zip(steps, mean, low, high, strict=False):
                curve_stats.append(
                    {
                        "env": env,
                        "variant": variant,
                        "timestep": int(t),
                        "n_seeds": len(group),
                        "mean": m,
                        "ci_low": lo,
                        "ci_high": hi,
                    }
                )
            ax.plot(steps, mean, label=f"{labels[variant]} (n={len(group)})", color=colours[variant])
            ax.fill_between(steps, low, high, color=colours[variant], alpha=0.15)
        ax.set_title(env)
        ax.set_xlabel("environment steps")
        ax.set_ylabel("evaluation return")
        ax.grid(alpha=0.3)
    axes[0][-1].legend(fontsize=7, loc="lower right")
    figure.suptitle("Learning curves: mean over seeds, 95% bootstrap band")
    figure.tight_layout(rect=(0, 0.06, 1, 1))
    writer.png(figure, "learning_curves.png")
    writer.csv("learning_curves.csv", curve_stats)

    # ------------------------------------------------------------ aggregates over tasks (rliable)
    aggregates: dict[str, dict[str, dict[str, tuple[float, float, float]]]] = {}
    matrices: dict[str, dict[str, np.ndarray]] = {}
    aggregate_rows = []
    seeds_used: dict[str, list[int]] = {}
    if norm_envs:
        for score in SCORES:
            score_dict = {}
            for variant in variants:
                matrix, seeds = score_matrix(table, variant, norm_envs, score)
                if len(seeds):
                    score_dict[variant] = matrix
                    seeds_used[variant] = seeds
            matrices[score] = score_dict
            aggregates[score] = aggregate_scores(score_dict, reps=reps) if score_dict else {}
            for variant, stats in aggregates[score].items():
                for name, (point, low, high) in stats.items():
                    aggregate_rows.append(
                        {
                            "score": score,
                            "variant": variant,
                            "statistic": name,
                            "point": point,
                            "ci_low": low,
                            "ci_high": high,
                            "n_runs": len(seeds_used[variant]),
                            "n_tasks": len(norm_envs),
                        }
                    )
        writer.csv("aggregates.csv", aggregate_rows)
    result["aggregates"] = aggregates

    if aggregates:
        shown = [s for s in SCORES if aggregates.get(s)]
        figure, axes = plt.subplots(
            len(shown),
            len(STATISTICS),
            figsize=(3.4 * len(STATISTICS), 0.32 * len(variants) * len(shown) + 1.6 * len(shown)),
            squeeze=False,
        )
        for row, score in enumerate(shown):
            names = [v for v in variants if v in aggregates[score]]
            for col, statistic in enumerate(STATISTICS):
                ax = axes[row][col]
                for i, variant in enumerate(names):
                    point, low, high = aggregates[score][variant][statistic]
                    ax.errorbar(
                        point, i, xerr=[[point - low], [high - point]], fmt="o", color=colours[variant], capsize=3, lw=2
                    )
                ax.margins(x=0.15, y=0.1)
                ax.set_yticks(range(len(names)))
                ax.set_yticklabels([labels[v] for v in names] if col == 0 else [], fontsize=7)
                ax.set_title(f"{statistic} ({score})", fontsize=9)
                ax.grid(axis="x", alpha=0.3)
        figure.suptitle(f"Normalised scores over {', '.join(norm_envs)}: point and 95% stratified-bootstrap CI")
        figure.tight_layout(rect=(0, 0.07, 1, 0.97))
        writer.png(figure, "aggregates.png")

    # ------------------------------------------------------------ IQM over training (Figure 4 style)
    iqm_rows = []
    if norm_envs:
        fractions = _common_fractions(runs, norm_envs)
        figure, ax = plt.subplots(figsize=(6.5, 4.3))
        curve_dict = {}
        for variant in variants:
            if variant not in seeds_used:
                continue
            per_seed = []
            for seed in seeds_used[variant]:
                per_env = []
                for env in norm_envs:
                    run = next(r for r in runs if r.variant == variant and r.env == env and r.seed == seed)
                    ref = references[env]
                    normalised = (run.returns - ref["random"]) / (ref["expert"] - ref["random"])
                    per_env.append(np.interp(fractions, run.timesteps / float(run.record["steps"]), normalised))
                per_seed.append(np.stack(per_env, axis=0))  # [n_tasks, n_points]
            curve_dict[variant] = np.stack(per_seed, axis=0)  # [n_runs, n_tasks, n_points]
        if curve_dict:
            from rliable import metrics

            def iqm_over_time(scores: np.ndarray) -> np.ndarray:
                return np.array([metrics.aggregate_iqm(scores[..., j]) for j in range(scores.shape[-1])])

            points, intervals = {}, {}
            for variant, scores in curve_dict.items():
                point, low, high = stratified_bootstrap_ci(iqm_over_time, scores, reps=max(reps // 4, 200))
                points[variant], intervals[variant] = point, np.stack([low, high])
            for variant in curve_dict:
                ax.plot(fractions, points[variant], label=labels[variant], color=colours[variant])
                ax.fill_between(fractions, intervals[variant][0], intervals[variant][1], color=colours[variant], alpha=0.15)
                for j, fraction in enumerate(fractions):
                    iqm_rows.append(
                        {
                            "variant": variant,
                            "budget_fraction": fraction,
                            "iqm": points[variant][j],
                            "ci_low": intervals[variant][0][j],
                            "ci_high": intervals[variant][1][j],
                            "n_runs": curve_dict[variant].shape[0],
                            "n_tasks": len(norm_envs),
                        }
                    )
            ax.set_xlabel(
                "fraction of the training budget ("
                + ", ".join(f"{env}: {next(r for r in runs if r.env == env).record['steps']}" for env in norm_envs)
                + " steps)",
                fontsize=8,
            )
            ax.set_ylabel("IQM normalised score")
            ax.grid(alpha=0.3)
            ax.legend(fontsize=7)
            ax.set_title("IQM of normalised evaluation returns over training (95% CI)")
            figure.tight_layout(rect=(0, 0.08, 1, 1))
            writer.png(figure, "iqm_curve.png")
            writer.csv("iqm_curve.csv", iqm_rows)

    # ------------------------------------------------------------ probability of improvement
    poi: dict[str, tuple[float, float, float]] = {}
    poi_rows = []
    if matrices:
        from rliable import metrics

        t4_variants = [v for v in variants if _is_t4(runs, v) and v in seeds_used]
        for score in ("final", "auc"):
            pairs, names = {}, {}
            for t4 in t4_variants:
                backbone = next(r.backbone for r in runs if r.variant == t4)
                for base in variants:
                    if _is_t4(runs, base) or base not in seeds_used:
                        continue
                    if next(r.backbone for r in runs if r.variant == base) != backbone:
                        continue
                    key = f"{t4} > {base}"
                    pairs[key] = (matrices[score][t4], matrices[score][base])
                    names[key] = (t4, base)
            if not pairs:
                continue
            for key, (point, low, high) in probability_of_improvement(pairs, reps=reps).items():
                poi[f"{score}: {key}"] = (point, low, high)
                x, y = pairs[key]
                per_task = {
                    f"p_{env}": float(metrics.probability_of_improvement(x[:, [j]], y[:, [j]]))
                    for j, env in enumerate(norm_envs)
                }
                poi_rows.append(
                    {
                        "score": score,
                        "x": names[key][0],
                        "y": names[key][1],
                        "p_x_better": point,
                        "ci_low": low,
                        "ci_high": high,
                        **per_task,
                    }
                )
        if poi_rows:
            writer.csv("probability_of_improvement.csv", poi_rows)
            shown_scores = list(dict.fromkeys(row["score"] for row in poi_rows))
            figure, axes = plt.subplots(
                1,
                len(shown_scores),
                figsize=(7.5 * len(shown_scores), 0.4 * len(poi_rows) / len(shown_scores) + 1.8),
                squeeze=False,
            )
            for ax, score in zip(axes[0], shown_scores, strict=False):
                rows = [row for row in poi_rows if row["score"] == score]
                for i, row in enumerate(rows):
                    point = row["p_x_better"]
                    ax.errorbar(
                        point,
                        i,
                        xerr=[[point - row["ci_low"]], [row["ci_high"] - point]],
                        fmt="o",
                        color=colours[row["x"]],
                        capsize=3,
                        lw=2,
                    )
                ax.axvline(0.5, color="0.5", ls="--")
                ax.set_xlim(-0.02, 1.02)
                ax.set_yticks(range(len(rows)))
                ax.set_yticklabels([f"{labels[r['x']]} > {labels[r['y']]}" for r in rows], fontsize=7)
                ax.set_title(f"P(T4 better), {score} score, 95% CI", fontsize=9)
            figure.tight_layout(rect=(0, 0.1, 1, 1))
            writer.png(figure, "probability_of_improvement.png")
    result["poi"] = poi

    # ------------------------------------------------------------ trace length (Figure 4, right)
    trace_rows = []
    multistep = [v for v in variants if any(TRACE_TAGS[0] in r.scalars for r in runs if r.variant == v)]
    if multistep:
        figure, axes = plt.subplots(2, len(envs), figsize=(max(7.5, 5.2 * len(envs)), 7), squeeze=False)
        for col, env in enumerate(envs):
            for variant in multistep:
                group = [r for r in runs if r.env == env and r.variant == variant and TRACE_TAGS[0] in r.scalars]
                if not group:
                    continue
                width = int(group[0].record["eval_freq"])
                for row, tag in enumerate(TRACE_TAGS[:2]):
                    ends, values = _binned(group, tag, width)
                    keep = ~np.isnan(values).any(axis=0)
                    if not keep.any():
                        continue
                    mean, low, high = bootstrap_mean_ci(values[:, keep], reps=reps)
                    axes[row][col].plot(ends[keep], mean, color=colours[variant], label=labels[variant])
                    axes[row][col].fill_between(ends[keep], low, high, color=colours[variant], alpha=0.15)
                    for t, m, lo, hi in zip(ends[keep], mean, low, high, strict=False):
                        trace_rows.append(
                            {
                                "env": env,
                                "variant": variant,
                                "tag": tag,
                                "step_bin_end": int(t),
                                "n_seeds": len(group),
                                "mean": m,
                                "ci_low": lo,
                                "ci_high": hi,
                            }
                        )
                ends, values = _binned(group, TRACE_TAGS[2], width)
                keep = ~np.isnan(values).any(axis=0)
                if keep.any():
                    mean, low, high = bootstrap_mean_ci(values[:, keep], reps=reps)
                    for t, m, lo, hi in zip(ends[keep], mean, low, high, strict=False):
                        trace_rows.append(
                            {
                                "env": env,
                                "variant": variant,
                                "tag": TRACE_TAGS[2],
                                "step_bin_end": int(t),
                                "n_seeds": len(group),
                                "mean": m,
                                "ci_low": lo,
                                "ci_high": hi,
                            }
                        )
            axes[0][col].set_title(f"{env}: effective truncation length")
            axes[1][col].set_title(f"{env}: mean trace coefficient")
            for row in range(2):
                axes[row][col].set_xlabel("environment steps")
                axes[row][col].grid(alpha=0.3)
        axes[0][-1].legend(fontsize=7)
        figure.suptitle(
            "train/trace_length and train/trace_coef\n(mean of the logged values per evaluation interval, "
            "95% bootstrap band over seeds)",
            fontsize=9,
        )
        figure.tight_layout(rect=(0, 0.05, 1, 0.95))
        writer.png(figure, "trace_length.png")
        writer.csv("trace_length.csv", trace_rows)

    # ------------------------------------------------------------ cap-length ablation (Figure 1a)
    ablation_rows = _cap_ablation(runs, table, references, writer, reps)
    result["ablation"] = ablation_rows

    # ------------------------------------------------------------ the report's tables
    _report_tables(
        report,
        envs,
        norm_envs,
        variants,
        labels,
        runs,
        table,
        aggregates,
        seeds_used,
        poi_rows,
        trace_rows,
        ablation_rows,
        score_rows,
    )
    report += ["", "## Files", ""] + [f"- `{name}`" for name in [*writer.files, "report.md"]]
    (out / "report.md").write_text("\n".join(report) + "\n")
    return result


def _ordered_variants(runs: list[Run]) -> list[str]:
    order = {"one_step": 0, "sb3_nstep": 1, "nstep": 2, "pql": 3, "retrace": 4, "t4": 5}
    first = {}
    for run in runs:
        first.setdefault(
            run.variant,
            (
                run.backbone,
                order.get(run.operator, 9),
                run.cap_length,
                {"'paper'": 0, "'coupling'": 1}.get(run.record.get("params", {}).get("disagreement", ""), 0),
                run.variant,
            ),
        )
    return sorted(first, key=lambda v: first[v])


def _is_t4(runs: list[Run], variant: str) -> bool:
    return next(r.operator for r in runs if r.variant == variant) == "t4"


def _common_fractions(runs: list[Run], envs: Sequence[str]) -> np.ndarray:
    """The evaluation points (as fractions of the budget) of the env with the fewest evaluations."""
    best = None
    for env in envs:
        run = next(r for r in runs if r.env == env)
        fractions = run.timesteps / float(run.record["steps"])
        if best is None or len(fractions) < len(best):
            best = fractions
    return np.asarray(best, dtype=float)


def _cap_ablation(runs, table, references, writer, reps) -> list[dict[str, Any]]:
    import matplotlib.pyplot as plt

    groups: dict[tuple[str, str], set[int]] = {}
    for run in runs:
        if run.operator in ("t4", "pql", "nstep", "retrace"):
            groups.setdefault((run.backbone, run.operator), set()).add(run.cap_length)
    ablated = {key: sorted(caps) for key, caps in groups.items() if len(caps) >= 2}
    if not ablated:
        return []
    rows = []
    envs = list(dict.fromkeys(run.env for run in runs if run.env in references))
    for env in envs:
        for (backbone, operator), caps in ablated.items():
            for cap in caps:
                keys = [
                    (r.variant, r.env, r.seed)
                    for r in runs
                    if r.env == env
                    and r.backbone == backbone
                    and r.operator == operator
                    and r.cap_length == cap
                    and r.record.get("params", {}).get("disagreement", "'paper'") in ("'paper'", "paper")
                ]
                if not keys:
                    continue
                row: dict[str, Any] = {
                    "env": env,
                    "backbone": backbone,
                    "operator": operator,
                    "cap_length": cap,
                    "n_seeds": len(keys),
                }
                for score in ("final", "auc"):
                    mean, low, high = bootstrap_mean_ci(np.array([table[k][score] for k in keys]), reps=reps)
                    row.update({score: float(mean), f"{score}_ci_low": float(low), f"{score}_ci_high": float(high)})
                rows.append(row)
    # an (env, operator) with a single cap length is no ablation
    caps_found: dict[tuple[str, str, str], int] = {}
    for row in rows:
        key = (row["env"], row["backbone"], row["operator"])
        caps_found[key] = caps_found.get(key, 0) + 1
    rows = [row for row in rows if caps_found[(row["env"], row["backbone"], row["operator"])] >= 2]
    if not rows:
        return rows
    envs = list(dict.fromkeys(row["env"] for row in rows))
    writer.csv("cap_ablation.csv", rows)
    operators = list(dict.fromkeys(f"{row['backbone']}-{row['operator']}" for row in rows))
    colours = _colours(operators)
    figure, axes = plt.subplots(2, len(envs), figsize=(max(7.5, 5 * len(envs)), 7), squeeze=False)
    for col, env in enumerate(envs):
        for name in operators:
            sub = [row for row in rows if row["env"] == env and f"{row['backbone']}-{row['operator']}" == name]
            for r, score in enumerate(("final", "auc")):
                caps = [row["cap_length"] for row in sub]
                axes[r][col].errorbar(
                    caps,
                    [row[score] for row in sub],
                    yerr=[
                        [row[score] - row[f"{score}_ci_low"] for row in sub],
                        [row[f"{score}_ci_high"] - row[score] for row in sub],
                    ],
                    marker="o",
                    capsize=3,
                    label=name,
                    color=colours[name],
                )
                axes[r][col].set_xscale("log")
                axes[r][col].set_xticks(caps)
                axes[r][col].set_xticklabels([str(c) for c in caps])
                axes[r][col].set_title(f"{env}: {score} normalised score")
                axes[r][col].set_xlabel("cap length K")
                axes[r][col].grid(alpha=0.3)
    axes[0][-1].legend(fontsize=8)
    figure.suptitle("Cap-length ablation (mean over seeds, 95% bootstrap CI)", fontsize=10)
    figure.tight_layout(rect=(0, 0.05, 1, 0.97))
    writer.png(figure, "cap_ablation.png")

    # Figure 1a: learning curves per operator, darker = shorter cap
    figure, axes = plt.subplots(len(envs), len(ablated), figsize=(4.6 * len(ablated), 3.6 * len(envs)), squeeze=False)
    for r, env in enumerate(envs):
        for c, ((backbone, operator), caps) in enumerate(ablated.items()):
            ax = axes[r][c]
            cmap = plt.get_cmap({"t4": "Reds", "pql": "Blues", "nstep": "Greens"}.get(operator, "Greys"))
            for i, cap in enumerate(caps):
                group = [
                    run
                    for run in runs
                    if run.env == env
                    and run.backbone == backbone
                    and run.operator == operator
                    and run.cap_length == cap
                    and run.record.get("params", {}).get("disagreement", "'paper'") in ("'paper'", "paper")
                ]
                if not group:
                    continue
                length = min(len(run.timesteps) for run in group)
                mean = np.stack([run.returns[:length] for run in group]).mean(axis=0)
                shade = 0.95 - 0.6 * i / max(len(caps) - 1, 1)  # darker -> shorter cap
                ax.plot(group[0].timesteps[:length], mean, color=cmap(shade), label=f"K={cap} (n={len(group)})")
            ax.set_title(f"{env}: {backbone}-{operator}", fontsize=9)
            ax.grid(alpha=0.3)
            if ax.get_legend_handles_labels()[0]:
                ax.legend(fontsize=7)
    figure.suptitle("Cap-length ablation learning curves (mean over seeds; darker = shorter cap)", fontsize=10)
    figure.tight_layout(rect=(0, 0.06, 1, 0.96))
    writer.png(figure, "cap_ablation_curves.png")
    return rows


def _report_tables(
    report,
    envs,
    norm_envs,
    variants,
    labels,
    runs,
    table,
    aggregates,
    seeds_used,
    poi_rows,
    trace_rows,
    ablation_rows,
    score_rows,
) -> None:
    # Raw final returns per env
    report += ["", "## Final evaluation return per env (raw, mean +- std over seeds)", ""]
    rows = []
    for variant in variants:
        row = [labels[variant]]
        for env in envs:
            values = [run.returns[-1] for run in runs if run.variant == variant and run.env == env]
            row.append(f"{np.mean(values):.1f} +- {np.std(values):.1f} (n={len(values)})" if values else "-")
        rows.append(row)
    report.append(_markdown_table(["variant", *envs], rows))

    if aggregates:
        early = {}
        for env in norm_envs:
            sample = next(row for row in score_rows if row["env"] == env)
            early[env] = (sample["early_25_step"], sample["early_50_step"])
        report += [
            "",
            "## Aggregates over tasks (normalised; rliable's metrics, 95% stratified-bootstrap CIs)",
            "",
            f"Tasks: {', '.join(norm_envs)}; runs per variant: the seeds finished on every task "
            "(n below). Scores: `final` = last evaluation; `auc` = normalised area under the learning curve; "
            "`early_25`/`early_50` = evaluation at "
            + ", ".join(f"{env} {a}/{b} steps" for env, (a, b) in early.items())
            + ". Optimality gap: mean shortfall below 1 (lower is better).",
            "",
        ]
        for score in SCORES:
            if not aggregates.get(score):
                continue
            report += [f"### {score}", ""]
            rows = []
            for variant in variants:
                if variant not in aggregates[score]:
                    continue
                stats = aggregates[score][variant]
                rows.append([labels[variant], len(seeds_used[variant]), *(_fmt(*stats[name]) for name in STATISTICS)])
            report += [_markdown_table(["variant", "n", *STATISTICS], rows), ""]
        # Per-env normalised means for AUC and early scores
        report += ["### Per-env normalised scores (mean over seeds)", ""]
        rows = []
        for variant in variants:
            row = [labels[variant]]
            for env in norm_envs:
                keys = [k for k in table if k[0] == variant and k[1] == env]
                for score in ("early_25", "early_50", "auc", "final"):
                    row.append(_fmt(float(np.mean([table[k][score] for k in keys]))) if keys else "-")
            rows.append(row)
        header = ["variant"] + [f"{env} {s}" for env in norm_envs for s in ("early_25", "early_50", "auc", "final")]
        report += [_markdown_table(header, rows)]

    if poi_rows:
        report += ["", "## Probability of improvement of T4 over each baseline (95% CI)", ""]
        report += [
            "P(X > Y): probability that a random run of X scores above a random run of Y on a random task "
            "(Mann-Whitney, averaged over tasks); 0.5 = no difference. A CI that contains 0.5 means the runs "
            "cannot tell the two apart. The per-task columns are the point estimates on each task alone: a 0.5 "
            "overall can be a win on one task and a loss on the other.",
            "",
        ]
        rows = [
            [row["score"], labels[row["x"]], labels[row["y"]], _fmt(row["p_x_better"], row["ci_low"], row["ci_high"])]
            + [_fmt(row[f"p_{env}"]) for env in norm_envs]
            for row in poi_rows
        ]
        report.append(_markdown_table(["score", "X", "Y", "P(X > Y)", *[f"P on {env}" for env in norm_envs]], rows))
        better = sum(row["ci_low"] > 0.5 for row in poi_rows)
        worse = sum(row["ci_high"] < 0.5 for row in poi_rows)
        report += [
            "",
            f"Of these {len(poi_rows)} comparisons, **{better}** have a CI entirely above 0.5 (T4 better), "
            f"**{worse}** entirely below (T4 worse) and **{len(poi_rows) - better - worse}** contain 0.5 (the runs "
            "cannot tell the two apart).",
        ]

    if trace_rows:
        report += ["", "## Effective truncation length (train/trace_length)", ""]
        rows = []
        for env in envs:
            for variant in variants:
                sub = [
                    row
                    for row in trace_rows
                    if row["env"] == env and row["variant"] == variant and row["tag"] == TRACE_TAGS[0]
                ]
                if not sub:
                    continue
                p = [
                    row
                    for row in trace_rows
                    if row["env"] == env and row["variant"] == variant and row["tag"] == TRACE_TAGS[2]
                ]
                rows.append(
                    [
                        env,
                        labels[variant],
                        _fmt(sub[0]["mean"]),
                        _fmt(sub[len(sub) // 2]["mean"]),
                        _fmt(sub[-1]["mean"]),
                        _fmt(p[0]["mean"]) + " -> " + _fmt(p[-1]["mean"]) if p else "-",
                    ]
                )
        report.append(
            _markdown_table(
                ["env", "variant", "first interval", "middle", "last interval", "disagreement p (first -> last)"], rows
            )
        )

    if ablation_rows:
        report += ["", "## Cap-length ablation (normalised, mean over seeds, 95% bootstrap CI)", ""]
        rows = [
            [
                row["env"],
                f"{row['backbone']}-{row['operator']}",
                row["cap_length"],
                row["n_seeds"],
                _fmt(row["final"], row["final_ci_low"], row["final_ci_high"]),
                _fmt(row["auc"], row["auc_ci_low"], row["auc_ci_high"]),
            ]
            for row in ablation_rows
        ]
        report.append(_markdown_table(["env", "operator", "K", "n", "final", "auc"], rows))
