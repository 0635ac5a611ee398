"""
The trial tables, search histories and parameter importances of the tuning studies (benchmarks/walker-tuned/README.md).

    python benchmarks/walker-tuned/studies.py --storage-dir benchmarks/walker-tuned/studies --out benchmarks/walker-tuned

reads every ``<algo>.log`` journal of ``--storage-dir`` (study ``<algo>-<env>``, the names ``run_studies.sh`` gives)
and writes, into ``--out``:

- ``trials_<algo>.csv``: every trial but the placeholder: number, state, value, parameters, start, end and duration,
  the evaluations the pruner saw (``intermediate``), whether it is the packaged configuration or a rerun of a trial
  whose worker died, and why a failed trial failed;
- ``history.png`` / ``history.csv``: each study's trial values in the order they finished, with the best so far;
- ``importances.csv``: Optuna's importance of each searched parameter, fANOVA where scikit-learn is installed and
  PED-ANOVA (no extra dependency) otherwise, the evaluator named beside each (a study with one parameter gives it 1);
- ``studies.md``: per study, the counts, the packaged configuration's value, the best trial and its parameters, and the
  command that wrote these files.
"""

from __future__ import annotations

import argparse
import csv
import math
import shlex
import sys
from pathlib import Path
from typing import Any

import optuna

PLACEHOLDER = "placeholder"
PACKAGED = "sb3_t4_packaged"
RERUN = "sb3_t4_rerun_of"
FAILED = "sb3_t4_failed"


def load_study(path: Path) -> Any:
    from optuna.storages.journal import JournalFileBackend

    storage = optuna.storages.JournalStorage(JournalFileBackend(str(path)))
    names = optuna.get_all_study_names(storage)
    if len(names) != 1:
        raise SystemExit(f"{path}: expected one study, found {names}")
    return optuna.load_study(study_name=names[0], storage=storage)


def real_trials(study: Any) -> list[Any]:
    return [trial for trial in study.get_trials(deepcopy=False) if PLACEHOLDER not in trial.user_attrs]


def trial_rows(study: Any) -> tuple[list[str], list[dict[str, Any]]]:
    trials = real_trials(study)
    params = sorted({name for trial in trials for name in trial.params})
    columns = ["number", "state", "value", *params, "start", "end", "duration_s", "intermediate", "packaged", "rerun_of"]
    columns.append("failed")
    rows = []
    for trial in trials:
        end = trial.datetime_complete
        duration = (end - trial.datetime_start).total_seconds() if end and trial.datetime_start else None
        rows.append(
            {
                "number": trial.number,
                "state": trial.state.name,
                "value": trial.value,
                **{name: trial.params.get(name) for name in params},
                "start": trial.datetime_start.isoformat(timespec="seconds") if trial.datetime_start else "",
                "end": end.isoformat(timespec="seconds") if end else "",
                "duration_s": None if duration is None else round(duration, 1),
                "intermediate": " ".join(f"{step}:{value:.1f}" for step, value in sorted(trial.intermediate_values.items())),
                "packaged": bool(trial.user_attrs.get(PACKAGED)),
                "rerun_of": trial.user_attrs.get(RERUN, ""),
                "failed": trial.user_attrs.get(FAILED, ""),
            }
        )
    return columns, rows


def write_csv(path: Path, columns: list[str], rows: list[dict[str, Any]]) -> None:
    with open(path, "w", newline="") as file:
        writer = csv.DictWriter(file, fieldnames=columns)
        writer.writeheader()
        writer.writerows(rows)


def finished(study: Any) -> list[Any]:
    trials = [t for t in real_trials(study) if t.state == optuna.trial.TrialState.COMPLETE and t.value is not None]
    return sorted(trials, key=lambda trial: trial.datetime_complete)


def importances(study: Any) -> tuple[str, dict[str, float]]:
    """The evaluator's name and each parameter's importance (empty when there are too few trials to tell)."""
    complete = finished(study)
    names = sorted({name for trial in complete for name in trial.params})
    if len(names) == 1:
        return "one parameter", {names[0]: 1.0}
    if len(complete) < 2:
        return "", {}
    try:
        import sklearn  # noqa: F401  (fANOVA's random forest)

        name, evaluator = "fANOVA", optuna.importance.FanovaImportanceEvaluator(seed=0)
    except ImportError:
        name, evaluator = "PED-ANOVA", optuna.importance.PedAnovaImportanceEvaluator()
    try:
        return name, dict(optuna.importance.get_param_importances(study, evaluator=evaluator))
    except (RuntimeError, ValueError) as error:  # too few distinct trials for the evaluator
        print(f"{study.study_name}: no importances ({error})", file=sys.stderr)
        return name, {}


def plot_history(studies: dict[str, Any], path: Path) -> list[dict[str, Any]]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows: list[dict[str, Any]] = []
    figure, axes = plt.subplots(1, len(studies), figsize=(4.5 * len(studies), 3.6), squeeze=False, sharey=True)
    for axis, (algo, study) in zip(axes[0], studies.items(), strict=True):
        best = -math.inf
        xs, values, bests = [], [], []
        for order, trial in enumerate(finished(study), start=1):
            best = max(best, trial.value)
            xs.append(order)
            values.append(trial.value)
            bests.append(best)
            rows.append({"study": algo, "order": order, "number": trial.number, "value": trial.value, "best_so_far": best})
        packaged = [(i, t.value) for i, t in enumerate(finished(study), start=1) if t.user_attrs.get(PACKAGED)]
        axis.scatter(xs, values, s=14, label="trial")
        axis.step(xs, bests, where="post", color="black", label="best so far")
        if packaged:
            axis.scatter(*zip(*packaged, strict=True), s=50, marker="*", color="tab:red", label="packaged", zorder=3)
        if not xs:
            axis.text(0.5, 0.5, "no trial completed yet", ha="center", va="center", transform=axis.transAxes)
            axis.set_xticks([])
        axis.set_title(algo)
        axis.set_xlabel("completed trial")
        axis.grid(alpha=0.3)
    axes[0][0].set_ylabel("value (last evaluation return)")
    axes[0][0].legend(fontsize=8)
    figure.tight_layout()
    figure.savefig(path, dpi=120)
    plt.close(figure)
    return rows


def counts(study: Any) -> dict[str, int]:
    result: dict[str, int] = {}
    for trial in real_trials(study):
        result[trial.state.name] = result.get(trial.state.name, 0) + 1
    return result


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--storage-dir", type=Path, required=True)
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--order", nargs="+", default=["sac_t4", "sac", "sac_pql"], help="the studies, in table order")
    args = parser.parse_args(argv)
    optuna.logging.set_verbosity(optuna.logging.WARNING)
    paths = {path.stem: path for path in sorted(args.storage_dir.glob("*.log"))}
    order = [name for name in args.order if name in paths] + sorted(set(paths) - set(args.order))
    if not order:
        raise SystemExit(f"no study journal (*.log) in {args.storage_dir}")
    studies = {algo: load_study(paths[algo]) for algo in order}
    args.out.mkdir(parents=True, exist_ok=True)
    command = "python benchmarks/walker-tuned/studies.py " + " ".join(shlex.quote(a) for a in (argv or sys.argv[1:]))
    lines = ["# The tuning studies", "", f"Command: `{command}`", ""]
    importance_rows = []
    for algo, study in studies.items():
        columns, rows = trial_rows(study)
        write_csv(args.out / f"trials_{algo}.csv", columns, rows)
        found = counts(study)
        lines += [f"## {study.study_name}", ""]
        lines.append(", ".join(f"{found.get(s, 0)} {s.lower()}" for s in ("COMPLETE", "PRUNED", "FAIL", "RUNNING", "WAITING")))
        lines.append("")
        packaged = [t for t in finished(study) if t.user_attrs.get(PACKAGED)]
        if packaged:
            lines.append(
                f"- packaged configuration (trial {packaged[0].number}): value {packaged[0].value:.1f}, {packaged[0].params}"
            )
        complete = finished(study)
        if complete:
            best = max(complete, key=lambda trial: trial.value)
            lines.append(f"- best trial {best.number}: value {best.value:.1f}, {best.params}")
        evaluator, found_importances = importances(study)
        for name, value in found_importances.items():
            importance_rows.append({"study": algo, "parameter": name, "importance": round(value, 4), "evaluator": evaluator})
            lines.append(f"- importance of `{name}` ({evaluator}): {value:.2f}")
        lines += ["", f"Trials: [trials_{algo}.csv](trials_{algo}.csv)", ""]
    history = plot_history(studies, args.out / "history.png")
    write_csv(args.out / "history.csv", ["study", "order", "number", "value", "best_so_far"], history)
    write_csv(args.out / "importances.csv", ["study", "parameter", "importance", "evaluator"], importance_rows)
    lines += ["![search histories](history.png)", ""]
    (args.out / "studies.md").write_text("\n".join(lines))
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    sys.exit(main())
