"""Reading finished runs: ``done.json``, RL Zoo's evaluations, config and Monitor file, and the TensorBoard scalars."""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from sb3_t4.experiments.runner import DONE
from sb3_t4.operators import OPERATORS

__all__ = [
    "TRACE_TAGS",
    "DuplicateRunError",
    "Run",
    "independent_twin",
    "is_t4",
    "load_runs",
    "ordered_variants",
    "wall_clock",
]

TRACE_TAGS = ("train/trace_length", "train/trace_coef", "train/disagreement")
#: Report order of the critic targets that are not registered operators (before every operator but one-step).
_BASELINE_ORDER = {"one_step": -2, "sb3_nstep": -1}


@dataclasses.dataclass
class Run:
    """One finished run: its record (``done.json``), evaluations, logged trace scalars and wall-clock times."""

    folder: Path
    record: dict[str, Any]
    timesteps: np.ndarray  # [n_evals]
    returns: np.ndarray  # [n_evals], mean over the evaluation episodes
    config: dict[str, Any]
    scalars: dict[str, tuple[np.ndarray, np.ndarray]]  # tag -> (steps [n], values [n])
    wall_times: np.ndarray | None = None  # [n_evals] seconds since the start of training (Monitor file), None if unknown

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
    def chunk_length(self) -> int:
        """``C``, the chunk length of sequence sampling (1: independent segments, and every run made before it)."""
        return int(self.config.get("chunk_length", 1))

    @property
    def backbone(self) -> str:
        return self.record["algo"].split("_")[0]

    @property
    def operator_kwargs(self) -> dict[str, Any]:
        """The operator's own options as the run was given them (sb3_t4 0.1.0's ``disagreement`` key included)."""
        options = dict(self.config.get("operator_kwargs") or {})
        if "disagreement" in self.config:
            options.setdefault("disagreement", self.config["disagreement"])
        return options

    @property
    def disagreement(self) -> str:
        """T4's proxy as the run was given it (``paper`` unless the config says otherwise)."""
        return str(self.operator_kwargs.get("disagreement", "paper")).strip("'\"")


def _read_config(path: Path) -> dict[str, Any]:
    import yaml

    if not path.is_file():
        return {}
    with open(path) as file:
        loaded = yaml.load(file, Loader=yaml.UnsafeLoader)  # the zoo saves an OrderedDict
    return dict(loaded or {})


def _read_scalars(
    folder: Path, tags: Sequence[str] = TRACE_TAGS, pattern: str = "tb/**/events.out.tfevents.*"
) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    files = sorted(folder.glob(pattern))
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


def wall_clock(monitor_csv: Path, timesteps: np.ndarray) -> np.ndarray | None:
    """
    Seconds since the start of training at each of ``timesteps``, from the training env's Monitor file: the
    cumulative episode lengths give the step at the end of each episode and ``t`` its wall-clock time; in between
    they are interpolated linearly (evaluation time is included, as it is in what a user waits). ``None`` without a
    Monitor file or finished episode.
    """
    try:
        data = np.loadtxt(monitor_csv, delimiter=",", skiprows=2, ndmin=2)
    except (OSError, ValueError):
        return None
    if data.size == 0:
        return None
    steps = np.concatenate([[0.0], np.cumsum(data[:, 1])])
    seconds = np.concatenate([[0.0], data[:, 2]])
    if steps[-1] <= 0:
        return None
    rate = seconds[-1] / steps[-1]  # beyond the last finished episode: its average pace
    times = np.interp(timesteps, steps, seconds)
    beyond = np.asarray(timesteps, dtype=float) > steps[-1]
    times[beyond] = seconds[-1] + (np.asarray(timesteps, dtype=float)[beyond] - steps[-1]) * rate
    return times


def _read_run(folder: Path, record: dict[str, Any], read_scalars: bool) -> Run | None:
    """
    One finished run from its folder; None without evaluations. A run made of several segments (``segments`` in
    ``done.json``: it went on from checkpoints, :mod:`sb3_t4.experiments.checkpoints`) is read as one: each segment
    gives its evaluations and scalars after its start, up to the next segment's start, and its wall-clock times
    after the compute time of the run before it.
    """
    segments = record.get("segments")
    if not segments:
        candidates = sorted(folder.glob(f"zoo/*/{record['env']}_*/evaluations.npz"))
        if not candidates:
            return None
        zoo_run = candidates[0].parent
        evaluations = np.load(zoo_run / "evaluations.npz")
        timesteps = np.asarray(evaluations["timesteps"], dtype=np.int64)
        return Run(
            folder=folder,
            record=record,
            timesteps=timesteps,
            returns=np.asarray(evaluations["results"], dtype=float).mean(axis=1),
            config=_read_config(zoo_run / record["env"] / "config.yml"),
            scalars=_read_scalars(folder) if read_scalars else {},
            wall_times=wall_clock(zoo_run / "0.monitor.csv", timesteps),
        )
    parts_t, parts_r, parts_w = [], [], []
    scalars: dict[str, tuple[np.ndarray, np.ndarray]] = {}
    wall_known = True
    ends = [int(segment["start"]) for segment in segments[1:]] + [None]
    for segment, end in zip(segments, ends, strict=True):
        start = int(segment["start"])
        zoo_run = folder / "zoo" / record["algo"] / segment["zoo"]
        try:
            evaluations = np.load(zoo_run / "evaluations.npz")
        except OSError:
            continue  # a segment that stopped before its first evaluation
        timesteps = np.asarray(evaluations["timesteps"], dtype=np.int64)
        keep = (timesteps > start) if end is None else (timesteps > start) & (timesteps <= end)
        parts_t.append(timesteps[keep])
        parts_r.append(np.asarray(evaluations["results"], dtype=float).mean(axis=1)[keep])
        seconds = wall_clock(zoo_run / "0.monitor.csv", timesteps[keep] - start)
        if seconds is None:
            wall_known = wall_known and not keep.any()
        else:
            parts_w.append(seconds + float(segment.get("wall_time_s", 0.0)))
        if read_scalars and segment.get("tensorboard"):
            for tag, (steps, values) in _read_scalars(
                folder, pattern=f"{segment['tensorboard']}/events.out.tfevents.*"
            ).items():
                within = (steps > start) if end is None else (steps > start) & (steps <= end)
                if tag in scalars:
                    steps, values = (
                        np.concatenate([scalars[tag][0], steps[within]]),
                        np.concatenate([scalars[tag][1], values[within]]),
                    )
                else:
                    steps, values = steps[within], values[within]
                scalars[tag] = (steps, values)
    if not parts_t:
        return None
    first = folder / "zoo" / record["algo"] / segments[0]["zoo"]
    return Run(
        folder=folder,
        record=record,
        timesteps=np.concatenate(parts_t),
        returns=np.concatenate(parts_r),
        config=_read_config(first / record["env"] / "config.yml"),
        scalars=scalars,
        wall_times=np.concatenate(parts_w) if wall_known and parts_w else None,
    )


class DuplicateRunError(ValueError):
    """One run (preset, variant, env, seed) found in two folders of an analysis."""


def log_dirs_of(log_dir: str | Path | Sequence[str | Path]) -> list[Path]:
    """One folder, or several, as a list of paths."""
    return [Path(log_dir)] if isinstance(log_dir, str | Path) else [Path(folder) for folder in log_dir]


def load_runs(log_dir: str | Path | Sequence[str | Path], preset: str | None = None, read_scalars: bool = True) -> list[Run]:
    """
    Every finished run under ``log_dir`` (searched recursively for ``done.json``), optionally of one preset.

    ``log_dir`` may be several folders, e.g. the log dirs of two installs that ran parts of one preset; a run (its
    preset, variant, env and seed) found in two of them is an error, since it would count as two seeds.
    """
    runs = []
    seen: dict[tuple[Any, ...], Path] = {}
    dones = [done for folder in log_dirs_of(log_dir) for done in sorted(folder.rglob(DONE))]
    for done in dones:
        with open(done) as file:
            record = json.load(file)
        if preset is not None and record.get("preset") != preset:
            continue
        folder = done.parent
        key = (record.get("preset"), record.get("variant"), record.get("env"), record.get("seed"))
        if key in seen:
            if seen[key].resolve() == folder.resolve():
                continue  # the same folder reached twice (nested or repeated log dirs)
            raise DuplicateRunError(
                f"run {'/'.join(map(str, key))} is in two folders, {seen[key]} and {folder}: "
                "keep one, or analyse the log dirs apart"
            )
        seen[key] = folder
        run = _read_run(folder, record, read_scalars)
        if run is not None:
            runs.append(run)
    return runs


def operator_rank(operator: str) -> tuple[int, str]:
    """Report rank of a critic target: one-step, SB3's n-step, then the registered operators by ``order``."""
    if operator in _BASELINE_ORDER:
        return _BASELINE_ORDER[operator], operator
    cls = OPERATORS.get(operator)
    return (cls.order if cls is not None else 1_000), operator


def ordered_variants(runs: list[Run]) -> list[str]:
    """The variants of ``runs`` in report order: backbone, critic target, cap length, T4 proxy, name."""
    first: dict[str, tuple[Any, ...]] = {}
    for run in runs:
        first.setdefault(
            run.variant,
            (run.backbone, operator_rank(run.operator), run.cap_length, run.disagreement != "paper", run.variant),
        )
    return sorted(first, key=lambda v: first[v])


def independent_twin(runs: list[Run], variant: str) -> str | None:
    """
    For a variant run with sequence sampling (``chunk_length > 1``), the variant that differs from it only in using
    independent segments (same backbone, target, cap length and operator options, ``chunk_length`` 1); ``None`` for
    any other variant or when no such twin was run.
    """
    run = next(r for r in runs if r.variant == variant)
    if run.chunk_length == 1:
        return None
    key = (run.backbone, run.operator, run.cap_length, run.operator_kwargs)
    for other in runs:
        if other.chunk_length == 1 and (other.backbone, other.operator, other.cap_length, other.operator_kwargs) == key:
            return other.variant
    return None


def is_t4(runs: list[Run], variant: str) -> bool:
    """Whether ``variant``'s runs use T4 (the variants the report compares with each baseline)."""
    return next(r.operator for r in runs if r.variant == variant) == "t4"
