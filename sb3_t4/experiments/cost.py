"""
What a preset costs, measured from the runs already finished where there are any: each finished run's wall time
(``done.json``), and for a run still to do the measured seconds per env step of the same variant on the same env
(else of the same algorithm on that env, times ``K / 5`` for a multi-step operator run with a cap ``K > 5``: its
target passes grow with the segment), falling back to :func:`~sb3_t4.experiments.presets.estimate_cost`'s
single-core speeds only where nothing comparable has finished.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

from sb3_t4.experiments.presets import STEPS_PER_SECOND, Preset, runs_of
from sb3_t4.experiments.runner import DONE, read_record, run_path

__all__ = ["PresetCost", "finished_speeds", "measured_cost"]


@dataclasses.dataclass(frozen=True)
class PresetCost:
    """Core-hours of a preset: done so far, and to come by measured or by assumed speeds."""

    runs: int
    finished: int
    done_core_hours: float
    measured_core_hours: float  # of the runs to do, priced by a measured speed
    measured_runs: int
    assumed_core_hours: float  # of the runs to do, priced by the speeds of benchmarks/speed.md
    assumed_runs: int
    #: the runs whose record cannot be read (priced as runs to do), one line each naming the file and what to do
    unreadable: tuple[str, ...] = ()

    @property
    def total_core_hours(self) -> float:
        return self.done_core_hours + self.measured_core_hours + self.assumed_core_hours

    def wall_hours(self, workers: int) -> float:
        """Wall time of what is left with ``workers`` single-core workers (runs packed evenly)."""
        return (self.measured_core_hours + self.assumed_core_hours) / max(workers, 1)


def finished_speeds(log_dir: str | Path) -> dict[tuple[str, str], list[float]]:
    """Seconds per env step of every finished run under ``log_dir``, keyed by ``(variant, env)`` and ``(algo, env)``."""
    speeds: dict[tuple[str, str], list[float]] = {}
    for done in Path(log_dir).rglob(DONE):
        state = read_record(done.parent)
        if not state.finished:
            continue
        record = state.record or {}
        try:
            seconds = float(record["wall_time_s"]) / float(record["steps"])
        except (TypeError, ValueError, KeyError, ZeroDivisionError):
            continue
        speeds.setdefault((record["variant"], record["env"]), []).append(seconds)
        speeds.setdefault((f"algo:{record['algo']}", record["env"]), []).append(seconds)
    return speeds


def measured_cost(preset: Preset, log_dir: str | Path) -> PresetCost:
    """The cost of ``preset`` given the runs finished under ``log_dir`` (see the module docstring)."""
    log_dir = Path(log_dir)
    speeds = finished_speeds(log_dir)
    done_s = measured_s = assumed_s = 0.0
    finished = measured_runs = assumed_runs = 0
    unreadable = []
    runs = runs_of(preset)
    for variant, budget, seed in runs:
        state = read_record(log_dir / run_path(preset.name, variant.name, budget.env, seed))
        if state.unreadable:
            unreadable.append(state.problem)
        elif state.finished:
            try:
                done_s += float((state.record or {})["wall_time_s"])
                finished += 1
                continue
            except (TypeError, ValueError, KeyError):
                pass
        known = speeds.get((variant.name, budget.env))
        factor = 1.0
        if not known:
            known = speeds.get((f"algo:{variant.algo}", budget.env))
            factor = max(1.0, int(dict(variant.params).get("cap_length", 5)) / 5)
        if known:
            measured_s += budget.steps * sum(known) / len(known) * factor
            measured_runs += 1
        else:
            speed = STEPS_PER_SECOND.get(variant.name.split("_cap")[0], STEPS_PER_SECOND.get(variant.algo, 80.0))
            assumed_s += budget.steps / speed
            assumed_runs += 1
    return PresetCost(
        runs=len(runs),
        finished=finished,
        done_core_hours=done_s / 3600,
        measured_core_hours=measured_s / 3600,
        measured_runs=measured_runs,
        assumed_core_hours=assumed_s / 3600,
        assumed_runs=assumed_runs,
        unreadable=tuple(unreadable),
    )
