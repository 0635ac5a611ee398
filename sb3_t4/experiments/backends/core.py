"""
What every backend shares: the :class:`Backend` interface the grid driver (:func:`sb3_t4.experiments.grid.run_preset`)
calls, a run's :class:`Outcome`, the one-line :class:`BackendError`, the checks of the optional engines, and
:func:`run_command`, through which the tuning workers run on every backend.
"""

from __future__ import annotations

import abc
import dataclasses
import importlib
import importlib.util
import os
import signal
import subprocess
import sys
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any, ClassVar

from sb3_t4.experiments.runner import RunResult, RunSpec, parent_death_kill, single_thread_env

__all__ = [
    "INSTALL",
    "KEPT",
    "Backend",
    "BackendError",
    "Outcome",
    "check_installed",
    "error_line",
    "failed_status",
    "remote_outcome",
    "require",
    "run_command",
    "run_key",
    "run_name",
]


#: What to install for each optional engine (the package's extras name the same).
INSTALL = {"ray": "pip install 'ray[default]'  (the ray extra)", "submitit": "pip install submitit  (the slurm extra)"}


class BackendError(ValueError):
    """A backend that cannot be used as asked (a missing extra, an unreachable cluster, a bad option)."""


def require(module: str, backend: str) -> Any:
    """Import ``module`` for ``backend``, or raise a one-line :class:`BackendError` naming what to install."""
    try:
        return importlib.import_module(module)
    except ImportError:
        raise BackendError(f"the {backend} backend needs {module}, which is not installed: {INSTALL[module]}") from None


def check_installed(module: str, backend: str) -> None:
    """Raise a one-line :class:`BackendError` unless ``module`` can be imported (without importing it)."""
    try:
        found = importlib.util.find_spec(module) is not None
    except (ImportError, ValueError):
        found = False
    if not found:
        raise BackendError(f"the {backend} backend needs {module}, which is not installed: {INSTALL[module]}")


def run_name(spec: RunSpec) -> str:
    """A run as the progress lines name it."""
    return f"{spec.variant.name} {spec.env} seed {spec.seed}"


def run_key(spec: RunSpec) -> str:
    """A run's key between the driver and its workers: its folder relative to the log dir."""
    return spec.folder("").as_posix()


@dataclasses.dataclass(frozen=True)
class Outcome:
    """A run that ended: whether it succeeded, the status printed for it and how long it took; for a run stopped by a
    full device, which device (:func:`~sb3_t4.experiments.disk.full_device`), upon which the driver stops the grid."""

    spec: RunSpec
    ok: bool
    status: str
    seconds: float
    disk_full: str | None = None


class Backend(abc.ABC):
    """
    Where runs execute. :func:`~sb3_t4.experiments.grid.run_preset` calls :meth:`open` (connect, check; raise
    :class:`BackendError` before anything is submitted), :meth:`submit` once with the runs to do, then :meth:`poll`
    and :meth:`running` until every run has ended, :meth:`cancel` on an interruption, and :meth:`close` at the end.
    """

    name: ClassVar[str]
    #: seconds between two polls of the driver's loop
    poll_interval: ClassVar[float] = 0.5
    #: what an interruption does, for the message printed then
    stop_note: ClassVar[str] = "stopping the workers"

    log_dir: Path
    extra_env: dict[str, str]

    def open(self, log_dir: Path, extra_env: dict[str, str], say: Callable[[str], None]) -> None:
        """Get ready to run: ``log_dir`` is the root of the run folders, ``say`` prints a progress line."""
        self.log_dir, self.extra_env, self.say = Path(log_dir), dict(extra_env), say

    @abc.abstractmethod
    def describe(self) -> str:
        """Where the runs go, for the plan line (``2 worker(s)``, ``the Ray cluster at ...``)."""

    @abc.abstractmethod
    def submit(self, specs: Sequence[RunSpec]) -> None:
        """Hand over every run to do."""

    @abc.abstractmethod
    def poll(self) -> list[Outcome]:
        """The runs that ended since the last call (their folders are laid out and, on success, finished)."""

    @abc.abstractmethod
    def running(self) -> dict[RunSpec, int]:
        """The runs executing now, with their env steps so far."""

    @abc.abstractmethod
    def cancel(self) -> None:
        """Stop every run not ended (no folder is left looking finished)."""

    def close(self) -> None:
        """Release the engine (after the last run or after :meth:`cancel`); nothing to release by default."""
        return None


def start_command(arguments: list[str], folder: Path, extra_env: dict[str, str] | None = None) -> subprocess.Popen:
    """
    Start ``python ARGUMENTS`` (this process's interpreter) in ``folder`` (created), with one thread, in a session of
    its own that dies with this process's thread, its output in ``folder/train.log`` after a ``$ command`` line.
    """
    command = [sys.executable, *arguments]
    folder.mkdir(parents=True, exist_ok=True)
    with open(folder / "train.log", "w") as log:
        log.write("$ " + " ".join(command) + "\n")
        log.flush()
        return subprocess.Popen(
            command,
            cwd=folder,
            env=single_thread_env(**(extra_env or {})),
            stdout=log,
            stderr=subprocess.STDOUT,
            start_new_session=True,
            preexec_fn=parent_death_kill(),
        )


def run_command(arguments: list[str], folder: str, extra_env: dict[str, str] | None = None) -> int:
    """
    Run ``python ARGUMENTS`` in ``folder`` as :func:`start_command` starts it; return its exit status. The tuning workers
    run through it on every backend; the command dies with the thread that runs this (a cancelled Ray task, an ended
    Slurm job).
    """
    process = start_command(arguments, Path(folder), extra_env)
    try:
        return process.wait()
    except BaseException:
        try:
            os.killpg(process.pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
        process.wait()
        raise


#: The status of a run whose folder was found finished when it was to be emptied (finished by another process).
KEPT = "kept: its folder holds a done.json written since the grid was planned"


def failed_status(returncode: int, log: Path, host: str | None = None, disk_full: str | None = None) -> str:
    """``FAILED (exit N[ on HOST], see LOG)``; for a run stopped by a full device, ``FAILED (the device holding ... is
    full (... free)[ on HOST], see LOG)``."""
    where = f" on {host}" if host else ""
    return f"FAILED ({disk_full}{where}, see {log})" if disk_full else f"FAILED (exit {returncode}{where}, see {log})"


def remote_outcome(spec: RunSpec, result: RunResult, folder: Path) -> Outcome:
    """The :class:`Outcome` of a run that a worker (Ray task, Slurm job) finished and reported."""
    if result.kept:
        return Outcome(spec, True, KEPT, 0.0)
    if result.ok:
        return Outcome(spec, True, "done", result.wall_time_s)
    status = failed_status(result.returncode, folder / "train.log", result.host, result.disk_full)
    return Outcome(spec, False, status, result.wall_time_s, result.disk_full)


def error_line(error: BaseException) -> str:
    text = str(error).strip()
    lines = [line.strip() for line in text.splitlines() if line.strip()]
    return f"{type(error).__name__}: {lines[-1] if lines else ''}"[:300]
