"""
Where the runs of :func:`sb3_t4.experiments.runner.run_preset` execute: this machine's process pool (``local``, the
default), Ray tasks (``ray``) or a Slurm job array through submitit (``slurm``).

Every backend executes a run the same way (the zoo command of :meth:`~sb3_t4.experiments.runner.RunSpec.command`, one
thread, in an emptied run folder; ``done.json`` last, on success), so the run folders are the same whichever backend
wrote them:

- ``local``: ``--n-jobs`` subprocesses, each writing its run folder in place.
- ``ray``: one Ray task per run, reserving ``cpus_per_run`` CPUs, that runs the zoo in a scratch folder on its node and
  sends the folder back (a gzipped tar) when the zoo has exited; the driver lays it out under the log dir and writes
  ``done.json``. With ``shared_log_dir`` (a log dir that every node mounts at the same path) the task writes in place.
  A task whose worker process or node dies is retried from scratch by Ray (``retries``); a zoo exiting non-zero is a
  failed run (its folder, ``train.log`` included, comes back) and is not retried. A task holds its CPUs from its start
  to its end: it never waits on Ray (a task blocked in ``ray.get`` lends its CPUs to the next task). Tasks report their
  env steps to a small actor without waiting for it, so that the progress estimate moves while the first runs are still
  going; that actor is best effort: Ray restarts it, the driver recreates it, and while it is away only the progress
  lines stand still.
- ``slurm``: one job array (one run per array task) on a log dir on the cluster's shared filesystem; the job writes its
  folder in place. A job that ends without a result (its node failed, it was killed) is submitted again (``retries``);
  submitit requeues preempted jobs itself. The executor is injectable (``executor``): the tests pass submitit's local
  executor, the same code path without ``sbatch``.

Ray and submitit are imported only when their backend is used (the ``ray`` and ``slurm`` extras); everything that can
be checked (a missing extra, an unreachable Ray address, a bad option) is an error before anything is submitted.
"""

from __future__ import annotations

import abc
import argparse
import dataclasses
import importlib
import importlib.util
import io
import logging
import math
import os
import platform
import re
import shutil
import signal
import socket
import subprocess
import sys
import tarfile
import tempfile
import time
import uuid
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any, ClassVar

from sb3_t4.experiments.runner import (
    DONE,
    RunResult,
    RunSpec,
    _die_with_parent,
    _Job,
    execute_run,
    monitor_steps,
    single_thread_env,
    write_done,
)

__all__ = [
    "BACKENDS",
    "Backend",
    "BackendError",
    "LocalBackend",
    "Outcome",
    "RayBackend",
    "SlurmBackend",
    "add_backend_arguments",
    "backend_from_arguments",
    "connect_ray",
    "make_backend",
    "parse_slurm_time",
    "run_command",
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


def _check_installed(module: str, backend: str) -> None:
    try:
        found = importlib.util.find_spec(module) is not None
    except (ImportError, ValueError):
        found = False
    if not found:
        raise BackendError(f"the {backend} backend needs {module}, which is not installed: {INSTALL[module]}")


def _run_name(spec: RunSpec) -> str:
    return f"{spec.variant.name} {spec.env} seed {spec.seed}"


def _key(spec: RunSpec) -> str:
    """A run's key between the driver and its workers: its folder relative to the log dir."""
    return spec.folder("").as_posix()


@dataclasses.dataclass(frozen=True)
class Outcome:
    """A run that ended: whether it succeeded, the status printed for it and how long it took."""

    spec: RunSpec
    ok: bool
    status: str
    seconds: float


class Backend(abc.ABC):
    """
    Where runs execute. :func:`~sb3_t4.experiments.runner.run_preset` calls :meth:`open` (connect, check; raise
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


# ---------------------------------------------------------------------------------- local


class LocalBackend(Backend):
    """``n_jobs`` zoo subprocesses at a time on this machine, each writing its run folder in place."""

    name = "local"

    def __init__(self, n_jobs: int = 1):
        if n_jobs < 1:
            raise BackendError(f"--n-jobs must be at least 1, got {n_jobs}")
        self.n_jobs = n_jobs
        self.queue: list[RunSpec] = []
        self.jobs: list[_Job] = []

    def describe(self) -> str:
        return f"{self.n_jobs} worker(s)"

    def submit(self, specs: Sequence[RunSpec]) -> None:
        self.queue = list(specs)

    def poll(self) -> list[Outcome]:
        while self.queue and len(self.jobs) < self.n_jobs:
            spec = self.queue.pop(0)
            self.jobs.append(_Job(spec, spec.folder(self.log_dir), self.extra_env))
        outcomes = []
        for job in list(self.jobs):
            if job.process.poll() is None:
                continue
            self.jobs.remove(job)
            ok = job.finish()
            status = "done" if ok else f"FAILED (exit {job.process.returncode}, see {job.folder / 'train.log'})"
            outcomes.append(Outcome(job.spec, ok, status, time.time() - job.start))
        return outcomes

    def running(self) -> dict[RunSpec, int]:
        return {job.spec: monitor_steps(job.folder, job.spec) for job in self.jobs}

    def cancel(self) -> None:
        for job in self.jobs:
            job.stop()
        self.jobs, self.queue = [], []


# ---------------------------------------------------------------------------------- Ray

_ADDRESS = re.compile(r"^(?:ray://)?(?P<host>\[[^\]]+\]|[^:/\s]+):(?P<port>\d{1,5})$")


def _check_address(address: str | None) -> tuple[str, int] | None:
    """``None`` (a local instance), ``auto``, ``HOST:PORT`` or ``ray://HOST:PORT``; the host and port to reach, if any."""
    if address is None or address == "auto":
        return None
    match = _ADDRESS.match(address)
    if match is None or not 0 < int(match["port"]) < 65536:
        raise BackendError(f"--address must be auto, HOST:PORT or ray://HOST:PORT, got {address!r}")
    return match["host"].strip("[]"), int(match["port"])


#: What to do when the cluster refuses this driver's token (or its lack of one).
_TOKEN_FIX = (
    "give this machine the cluster's token (a copy of the head node's ~/.ray/auth_token, the file RAY_AUTH_TOKEN_PATH "
    "names, or RAY_AUTH_TOKEN), or set RAY_AUTH_MODE=disabled here if the cluster runs without token authentication "
    "(README, On a cluster)"
)


class _HeldStderr:
    """
    Holds back what is written to file descriptor 2 inside its block (Ray's C++ core logs there before it is connected)
    and writes it out at the end, unless :meth:`drop` was called (a failed connection says it in one line instead).
    With ``hold`` false it does nothing: a new local instance starts processes that would keep the held descriptor.
    """

    def __init__(self, hold: bool = True):
        self.hold, self.keep = hold, True

    def drop(self) -> None:
        self.keep = False

    def __enter__(self) -> _HeldStderr:
        if self.hold:
            sys.stderr.flush()
            self.saved, self.held = os.dup(2), tempfile.TemporaryFile()
            os.dup2(self.held.fileno(), 2)
        return self

    def __exit__(self, *_: object) -> None:
        if not self.hold:
            return
        sys.stderr.flush()
        os.dup2(self.saved, 2)
        os.close(self.saved)
        with self.held:
            self.held.seek(0)
            text = self.held.read().decode(errors="replace")
        if self.keep and text:
            sys.stderr.write(text)
            sys.stderr.flush()


def _first_sentence(error: BaseException) -> str:
    text = " ".join(str(error).split())
    return (text.split(". ", 1)[0].rstrip(".") if text else type(error).__name__)[:300]


def connect_ray(address: str | None, num_cpus: int, say: Callable[[str], None]) -> bool:
    """
    Connect this process to Ray: the cluster at ``address`` (``auto``, ``HOST:PORT``, ``ray://HOST:PORT``), or, without
    one, a new local instance with ``num_cpus`` CPUs listening on the loopback interface only. A Ray already initialised
    in this process is used as it is.

    :return: whether this call started the connection (and :func:`ray.shutdown` should end it)
    :raises BackendError: Ray is missing, or the cluster cannot be reached or refuses this driver's token (one line
        saying what to do)
    """
    target = _check_address(address)
    if address is None:
        # a local instance needs no network: keep it on 127.0.0.1 (read by Ray when it is first imported)
        os.environ.setdefault("RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER", "0")
    ray = require("ray", "ray")
    if target is not None:
        try:
            socket.create_connection(target, timeout=5).close()
        except OSError as error:
            raise BackendError(
                f"cannot reach the Ray cluster at {address} ({error}): start its head node with `ray start --head` "
                "(README, On a cluster), or leave --address out for a local instance"
            ) from None
    if ray.is_initialized():
        return False
    options: dict[str, Any] = {"logging_level": logging.WARNING, "log_to_driver": False}
    refused = getattr(ray.exceptions, "AuthenticationError", ())  # the Ray versions with token authentication
    with _HeldStderr(hold=address is not None) as stderr:
        try:
            if address is None:
                # "local": a new instance even where a `ray start` cluster runs on this machine
                ray.init(address="local", num_cpus=num_cpus, include_dashboard=False, **options)
            else:
                ray.init(address=address, **options)
        except refused as error:
            stderr.drop()
            raise BackendError(
                f"cannot authenticate to the Ray cluster at {address}: {_first_sentence(error)}: {_TOKEN_FIX}"
            ) from None
        except (ConnectionError, RuntimeError, ValueError, TimeoutError) as error:
            stderr.drop()
            raise BackendError(
                f"cannot connect to the Ray cluster at {address}: {_first_sentence(error)}: check that its head node "
                "runs (`ray status` there) and that --address is the address `ray start --head` printed "
                "(README, On a cluster)"
            ) from None
    resources = ray.cluster_resources()
    nodes = sum(1 for node in ray.nodes() if node.get("Alive"))
    where = "a local Ray instance" if address is None else f"the Ray cluster at {address}"
    say(f"connected to {where}: {nodes} node(s), {resources.get('CPU', 0):g} CPU(s)")
    return True


class _Progress:
    """
    The Ray actor that the tasks report to: per run, each attempt that reported (a task's own random id), its host and
    its env steps. It may restart or be recreated empty: every report carries all of it again, and the driver keeps
    what it has seen.
    """

    def __init__(self) -> None:
        self.runs: dict[str, dict[str, tuple[str, int]]] = {}

    def report(self, key: str, attempt: str, host: str, steps: int) -> None:
        self.runs.setdefault(key, {})[attempt] = (host, steps)

    def snapshot(self) -> dict[str, dict[str, tuple[str, int]]]:
        return {key: dict(attempts) for key, attempts in self.runs.items()}


def _report(progress: str, key: str, attempt: str, host: str, steps: int) -> None:
    """
    Send a report to the progress actor named ``progress`` and go on at once: the reply is not awaited (a task waiting
    on Ray lends its CPUs to another task), and an actor that is restarting or gone costs this report only.
    """
    import ray

    try:
        ray.get_actor(progress).report.remote(key, attempt, host, steps)
    except Exception:  # no actor by that name now (recreated by the driver's next poll), or Ray shutting down
        pass


def _pack(folder: Path) -> bytes:
    buffer = io.BytesIO()
    with tarfile.open(fileobj=buffer, mode="w:gz", compresslevel=6) as archive:
        archive.add(folder, arcname=".")
    return buffer.getvalue()


def _unpack(blob: bytes, folder: Path) -> None:
    """Lay out a packed run folder as ``folder`` (extracted beside it, then renamed over it)."""
    incoming = folder.with_name(folder.name + ".incoming")
    if incoming.exists():
        shutil.rmtree(incoming)
    incoming.mkdir(parents=True)
    with tarfile.open(fileobj=io.BytesIO(blob), mode="r:gz") as archive:
        if hasattr(tarfile, "data_filter"):
            archive.extractall(incoming, filter="data")
        else:  # Python < 3.10.12 / 3.11.4
            archive.extractall(incoming)
    if folder.exists():
        shutil.rmtree(folder)
    os.replace(incoming, folder)


_SCRATCH_PREFIX = "sb3_t4_run_"


def _clean_scratch(root: Path) -> None:
    """Delete the scratch folders of this node's tasks whose process is gone (a killed worker cannot clean up)."""
    for path in root.glob(f"{_SCRATCH_PREFIX}*_*"):
        try:
            pid = int(path.name[len(_SCRATCH_PREFIX) :].split("_", 1)[0])
            os.kill(pid, 0)
        except ProcessLookupError:
            shutil.rmtree(path, ignore_errors=True)
        except (ValueError, PermissionError, OSError):
            continue


def _ray_run(
    spec: RunSpec,
    target: str | None,
    extra_env: dict[str, str],
    progress: str,
    scratch_dir: str | None,
    report_interval: float,
) -> tuple[RunResult, bytes | None]:
    """
    One run as a Ray task: in ``target`` (a shared log dir; ``done.json`` written there) or in a scratch folder whose
    content is returned packed (the driver lays it out and writes ``done.json``). Its env steps go to the progress actor
    named ``progress``; nothing here waits on Ray, so the task keeps its CPUs until the run has ended.
    """
    key, attempt, host = _key(spec), uuid.uuid4().hex, platform.node()

    def report(steps: int) -> None:
        _report(progress, key, attempt, host, steps)

    report(0)
    if target is not None:
        return execute_run(spec, Path(target), extra_env, report, report_interval, write=True), None
    root = Path(scratch_dir) if scratch_dir else Path(tempfile.gettempdir())
    root.mkdir(parents=True, exist_ok=True)
    _clean_scratch(root)
    scratch = Path(tempfile.mkdtemp(prefix=f"{_SCRATCH_PREFIX}{os.getpid()}_", dir=root))
    try:
        folder = scratch / "run"
        result = execute_run(spec, folder, extra_env, report, report_interval, write=False)
        return result, _pack(folder)
    finally:
        shutil.rmtree(scratch, ignore_errors=True)


def _remote_outcome(spec: RunSpec, result: RunResult, folder: Path) -> Outcome:
    """The :class:`Outcome` of a run that a worker (Ray task, Slurm job) finished and reported."""
    if result.ok:
        return Outcome(spec, True, "done", result.wall_time_s)
    status = f"FAILED (exit {result.returncode} on {result.host}, see {folder / 'train.log'})"
    return Outcome(spec, False, status, result.wall_time_s)


def _error_line(error: BaseException) -> str:
    text = str(error).strip()
    lines = [line.strip() for line in text.splitlines() if line.strip()]
    return f"{type(error).__name__}: {lines[-1] if lines else ''}"[:300]


class RayBackend(Backend):
    """
    One Ray task per run, reserving ``cpus_per_run`` CPUs for its whole length; a named progress actor gathers the env
    steps of the running runs (best effort: asked without blocking, recreated when it is gone).

    :param address: the cluster (``auto``, ``HOST:PORT``, ``ray://HOST:PORT``); None starts a local instance with
        ``n_jobs`` CPUs
    :param n_jobs: CPUs of the local instance (without ``address``)
    :param cpus_per_run: CPUs each task reserves (the zoo itself uses one thread)
    :param retries: how many times Ray restarts a run whose worker process or node died
    :param shared_log_dir: the log dir is on a filesystem every node mounts at the same path: tasks write in place
    :param scratch_dir: where the tasks' scratch folders go on the worker nodes (default: their temporary directory)
    :param report_interval: seconds between two step reports of a task
    :param progress_timeout: seconds after which an unanswered progress request is given up (and asked again)
    """

    name = "ray"
    poll_interval = 1.0
    stop_note = "cancelling the Ray tasks"

    def __init__(
        self,
        address: str | None = None,
        n_jobs: int = 1,
        cpus_per_run: int = 1,
        retries: int = 2,
        shared_log_dir: bool = False,
        scratch_dir: str | None = None,
        report_interval: float = 5.0,
        progress_timeout: float = 30.0,
    ):
        if not isinstance(cpus_per_run, int) or cpus_per_run < 1:
            raise BackendError(f"--cpus-per-run must be an integer of at least 1, got {cpus_per_run!r}")
        if retries < 0:
            raise BackendError(f"--retries must be at least 0, got {retries}")
        if n_jobs < 1:
            raise BackendError(f"--n-jobs must be at least 1, got {n_jobs}")
        if address is None and cpus_per_run > n_jobs:
            raise BackendError(f"--cpus-per-run {cpus_per_run} does not fit a local Ray instance of --n-jobs {n_jobs} CPU(s)")
        _check_address(address)
        _check_installed("ray", "ray")
        self.address, self.n_jobs, self.cpus_per_run, self.retries = address, n_jobs, cpus_per_run, retries
        self.shared_log_dir, self.scratch_dir, self.report_interval = shared_log_dir, scratch_dir, report_interval
        self.progress_timeout = progress_timeout
        self.refs: dict[Any, RunSpec] = {}
        #: per run key, the attempts seen (in the order they appeared) with their host
        self.attempts: dict[str, dict[str, str]] = {}
        #: per run key, the env steps of its latest attempt, as last reported
        self.steps: dict[str, int] = {}
        self.owns_ray = False
        self.progress_name = f"sb3_t4_progress_{uuid.uuid4().hex[:12]}"
        self.progress: Any = None
        self.asked: tuple[Any, float] | None = None

    def describe(self) -> str:
        where = f"a local Ray instance ({self.n_jobs} CPUs)" if self.address is None else f"the Ray cluster at {self.address}"
        return f"{where}, {self.cpus_per_run} CPU(s) per run"

    def open(self, log_dir: Path, extra_env: dict[str, str], say: Callable[[str], None]) -> None:
        super().open(log_dir, extra_env, say)
        if self.shared_log_dir:
            self.log_dir = self.log_dir.resolve()
        self.owns_ray = connect_ray(self.address, self.n_jobs, say)
        import ray

        cpus = ray.cluster_resources().get("CPU", 0)
        if cpus < self.cpus_per_run:
            say(f"warning: the cluster has {cpus:g} CPU(s) now, fewer than --cpus-per-run {self.cpus_per_run}")
        self._progress_actor()
        self.task = ray.remote(_ray_run).options(num_cpus=self.cpus_per_run, max_retries=self.retries, retry_exceptions=False)

    def _progress_actor(self) -> Any:
        """The progress actor: the one under its name (alive or restarting), or a new one where it is gone."""
        import ray

        actor = ray.remote(_Progress).options(
            name=self.progress_name, get_if_exists=True, num_cpus=0, max_restarts=-1, max_task_retries=0
        )
        self.progress = actor.remote()
        return self.progress

    def submit(self, specs: Sequence[RunSpec]) -> None:
        for spec in specs:
            target = str(spec.folder(self.log_dir)) if self.shared_log_dir else None
            ref = self.task.remote(spec, target, self.extra_env, self.progress_name, self.scratch_dir, self.report_interval)
            self.refs[ref] = spec

    def _ask_progress(self) -> None:
        try:
            self.asked = (self.progress.snapshot.remote(), time.time())
        except Exception:  # the handle cannot take calls: ask a new one next poll
            self.asked, self.progress = None, None

    def _refresh(self) -> None:
        """Take the progress actor's answer if it has come (never waiting for it), and ask again. An actor that is away
        (restarting, dead, unreachable) means no progress this poll, never an error."""
        import ray

        if self.progress is None:
            try:
                self._progress_actor()
            except Exception:  # the cluster cannot create it now: no progress this poll
                return
        if self.asked is None:
            self._ask_progress()
            return
        ref, since = self.asked
        ready, _ = ray.wait([ref], timeout=0)
        if not ready:
            if time.time() - since > self.progress_timeout:
                self.asked, self.progress = None, None
            return
        self.asked = None
        try:
            snapshot = ray.get(ref)
        except Exception:  # ActorUnavailableError, ActorDiedError, ...: the actor under its name, or a new one
            self.progress = None
            return
        self._ask_progress()
        self._merge(snapshot)

    def _merge(self, snapshot: dict[str, dict[str, tuple[str, int]]]) -> None:
        outstanding = {_key(spec): spec for spec in self.refs.values()}
        for key, reports in snapshot.items():
            if key not in outstanding:
                continue
            seen = self.attempts.setdefault(key, {})
            for attempt, (host, _) in reports.items():
                if attempt in seen:
                    continue
                seen[attempt] = host
                if len(seen) > 1:
                    self.say(
                        f"{_run_name(outstanding[key])}: its worker was lost, restarted from scratch on {host} "
                        f"(attempt {len(seen)} of {self.retries + 1})"
                    )
            latest = next(reversed(seen))
            if latest in reports:
                self.steps[key] = reports[latest][1]

    def poll(self) -> list[Outcome]:
        import ray

        self._refresh()
        if not self.refs:
            return []
        ready, _ = ray.wait(list(self.refs), num_returns=len(self.refs), timeout=0)
        outcomes = []
        for ref in ready:
            spec = self.refs.pop(ref)
            folder = spec.folder(self.log_dir)
            try:
                result, archive = ray.get(ref)
            except ray.exceptions.RayError as error:
                attempts = len(self.attempts.get(_key(spec), ()))
                outcomes.append(Outcome(spec, False, f"FAILED ({_error_line(error)}; {attempts} attempt(s))", 0.0))
                continue
            if archive is not None:
                _unpack(archive, folder)
                if result.ok:
                    write_done(folder, result.record)
            outcomes.append(_remote_outcome(spec, result, folder))
        return outcomes

    def running(self) -> dict[RunSpec, int]:
        outstanding = {_key(spec): spec for spec in self.refs.values()}
        return {outstanding[key]: steps for key, steps in self.steps.items() if key in outstanding}

    def cancel(self) -> None:
        import ray

        for ref in list(self.refs):
            try:
                ray.cancel(ref, force=True)
            except Exception:  # a task that has just ended
                pass
        self.refs = {}

    def close(self) -> None:
        import ray

        if not ray.is_initialized():
            return
        try:
            ray.kill(ray.get_actor(self.progress_name))
        except Exception:  # gone already
            pass
        self.progress, self.asked = None, None
        if self.owns_ray:
            ray.shutdown()
            self.owns_ray = False


# ---------------------------------------------------------------------------------- Slurm

_TIME = re.compile(r"^(?:(?P<days>\d+)-)?(?P<a>\d+)(?::(?P<b>\d+))?(?::(?P<c>\d+))?$")


def parse_slurm_time(text: str) -> int:
    """
    A Slurm ``--time`` (``MM``, ``MM:SS``, ``HH:MM:SS``, ``D-HH``, ``D-HH:MM``, ``D-HH:MM:SS``) in whole minutes
    (rounded up).

    :raises BackendError: not one of those forms, or zero
    """
    match = _TIME.match(text.strip())
    if match is None:
        raise BackendError(f"--slurm-time must be MM, MM:SS, HH:MM:SS, D-HH, D-HH:MM or D-HH:MM:SS, got {text!r}")
    days = int(match["days"] or 0)
    parts = [int(part) for part in (match["a"], match["b"], match["c"]) if part is not None]
    if match["days"] is not None:  # D-HH[:MM[:SS]]
        hours, minutes, seconds = [*parts, 0, 0][:3]
    elif len(parts) == 3:
        hours, minutes, seconds = parts
    else:  # MM or MM:SS
        hours, (minutes, seconds) = 0, [*parts, 0][:2]
    total = ((days * 24 + hours) * 60 + minutes) * 60 + seconds
    if total <= 0:
        raise BackendError(f"--slurm-time must be positive, got {text!r}")
    return math.ceil(total / 60)


def estimated_minutes(spec: RunSpec, factor: float = 2.0, minimum: int = 60) -> int:
    """A run's time limit when none is given: ``factor`` times its estimate (:func:`~presets.estimate_cost`), at least
    ``minimum`` minutes."""
    from sb3_t4.experiments.presets import Preset, estimate_cost

    one = Preset(spec.preset, "", (spec.variant,), (spec.budget,), (spec.seed,))
    return max(minimum, math.ceil(estimate_cost(one)["core_hours"] * 60 * factor))


def _format_minutes(minutes: int) -> str:
    return f"{minutes // 1440}-{minutes % 1440 // 60:02d}:{minutes % 60:02d}:00"


def _slurm_run(spec: RunSpec, folder: str, extra_env: dict[str, str]) -> RunResult:
    """One run as a Slurm (array) task, written in place on the shared filesystem, ``done.json`` last."""
    return execute_run(spec, Path(folder), extra_env, write=True)


class SlurmBackend(Backend):
    """
    One Slurm job array through submitit, one run per array task, on a log dir on the cluster's shared filesystem.

    :param partition: ``--partition`` (default: the cluster's)
    :param time: ``--time`` of every task (Slurm's forms, :func:`parse_slurm_time`); default: twice the longest run's
        estimate, at least an hour
    :param cpus_per_task: ``--cpus-per-task``
    :param array_parallelism: at most that many array tasks at once (default: submitit's, 256)
    :param folder: submitit's folder for the pickled jobs and their logs (``%j`` is the job id; default
        ``<log_dir>/.submitit/%j``)
    :param retries: how many times a run whose job ended without a result (node failure, killed) is submitted again
    :param cluster: submitit's cluster (``slurm``; ``local`` runs the same code path on this machine, without sbatch)
    :param executor: ``folder -> submitit executor``, instead of ``submitit.AutoExecutor(folder, cluster=cluster)``
    :param result_grace_s: how long an ended job's result may take to appear on the shared filesystem before the job
        counts as ended without one
    """

    name = "slurm"
    poll_interval = 1.0
    stop_note = "cancelling the Slurm jobs"

    def __init__(
        self,
        partition: str | None = None,
        time: str | None = None,
        cpus_per_task: int = 1,
        array_parallelism: int | None = None,
        folder: str | Path | None = None,
        retries: int = 2,
        cluster: str = "slurm",
        executor: Callable[[Path], Any] | None = None,
        result_grace_s: float = 15.0,
    ):
        if cpus_per_task < 1:
            raise BackendError(f"--slurm-cpus-per-task must be at least 1, got {cpus_per_task}")
        if array_parallelism is not None and array_parallelism < 1:
            raise BackendError(f"--slurm-array-parallelism must be at least 1, got {array_parallelism}")
        if retries < 0:
            raise BackendError(f"--retries must be at least 0, got {retries}")
        self.minutes = parse_slurm_time(time) if time is not None else None
        _check_installed("submitit", "slurm")
        if executor is None and cluster == "slurm" and shutil.which("sbatch") is None:
            raise BackendError("the slurm backend needs sbatch on the PATH: run the driver on a Slurm login node")
        self.partition, self.cpus_per_task, self.array_parallelism = partition, cpus_per_task, array_parallelism
        self.folder, self.retries, self.cluster, self.make_executor = folder, retries, cluster, executor
        self.result_grace_s = result_grace_s
        self.jobs: dict[Any, RunSpec] = {}
        self.attempts: dict[RunSpec, int] = {}
        self.missing: dict[Any, float] = {}

    def describe(self) -> str:
        where = "a Slurm job array" if self.cluster == "slurm" else f"a submitit job array ({self.cluster} executor)"
        return where + (f" on partition {self.partition}" if self.partition else "")

    def open(self, log_dir: Path, extra_env: dict[str, str], say: Callable[[str], None]) -> None:
        super().open(log_dir, extra_env, say)
        self.log_dir = self.log_dir.resolve()
        self.submitit = require("submitit", "slurm")
        folder = Path(self.folder) if self.folder is not None else self.log_dir / ".submitit" / "%j"
        self.executor = (
            self.make_executor(folder)
            if self.make_executor is not None
            else self.submitit.AutoExecutor(folder=folder, cluster=self.cluster)
        )

    def parameters(self, name: str, minutes: int) -> dict[str, Any]:
        """submitit's parameters of a job array named ``name`` whose tasks last at most ``minutes``."""
        parameters: dict[str, Any] = {
            "name": name,
            "timeout_min": minutes,
            "cpus_per_task": self.cpus_per_task,
            "slurm_partition": self.partition,
            "slurm_array_parallelism": self.array_parallelism,
        }
        return {key: value for key, value in parameters.items() if value is not None}

    def _submit_one(self, spec: RunSpec) -> Any:
        return self.executor.submit(_slurm_run, spec, str(spec.folder(self.log_dir)), self.extra_env)

    def submit(self, specs: Sequence[RunSpec]) -> None:
        minutes = self.minutes if self.minutes is not None else max(estimated_minutes(spec) for spec in specs)
        parameters = self.parameters(f"sb3_t4_{specs[0].preset}", minutes)
        self.executor.update_parameters(**parameters)
        for spec in specs:  # a leftover would look like a started run
            folder = spec.folder(self.log_dir)
            if folder.exists():
                shutil.rmtree(folder)
        with self.executor.batch():
            jobs = [self._submit_one(spec) for spec in specs]
        for job, spec in zip(jobs, specs, strict=True):
            self.jobs[job] = spec
            self.attempts[spec] = 1
        array = jobs[0].job_id.split("_")[0] if jobs else "?"
        self.say(f"submitted {len(jobs)} array task(s) as job {array}, --time {_format_minutes(minutes)}")

    def poll(self) -> list[Outcome]:
        utils = self.submitit.core.utils
        outcomes = []
        for job, spec in list(self.jobs.items()):
            if not job.done():
                continue
            if not job.paths.result_pickle.exists():  # it may still be on its way through the shared filesystem
                if time.time() - self.missing.setdefault(job, time.time()) < self.result_grace_s:
                    continue
            del self.jobs[job]
            self.missing.pop(job, None)
            folder = spec.folder(self.log_dir)
            try:
                if not job.paths.result_pickle.exists():
                    raise utils.UncompletedJobError(f"job {job.job_id} ended without a result")
                result: RunResult = job.result()
            except utils.UncompletedJobError:  # ended without a result: node failure, killed
                if self.attempts[spec] <= self.retries:
                    self.attempts[spec] += 1
                    retry = self._submit_one(spec)
                    self.jobs[retry] = spec
                    self.say(
                        f"{_run_name(spec)}: job {job.job_id} ended without a result, submitted again as job "
                        f"{retry.job_id} (attempt {self.attempts[spec]} of {self.retries + 1})"
                    )
                    continue
                times = self.attempts[spec]
                status = f"FAILED (job {job.job_id} ended without a result {times} time(s), see {job.paths.stderr})"
                outcomes.append(Outcome(spec, False, status, 0.0))
                continue
            except utils.FailedJobError as error:  # an exception in the job (a timeout, among others)
                status = f"FAILED (job {job.job_id}: {_error_line(error)}, see {job.paths.stderr})"
                outcomes.append(Outcome(spec, False, status, 0.0))
                continue
            outcomes.append(_remote_outcome(spec, result, folder))
        return outcomes

    def running(self) -> dict[RunSpec, int]:
        steps = {}
        for spec in self.jobs.values():
            folder = spec.folder(self.log_dir)
            if (folder / DONE).is_file():  # ended, not polled yet
                steps[spec] = spec.budget.steps
            elif (folder / "train.log").is_file():
                steps[spec] = monitor_steps(folder, spec)
        return steps

    def cancel(self) -> None:
        jobs = list(self.jobs)
        self.jobs = {}
        slurm = [job for job in jobs if isinstance(job, self.submitit.SlurmJob)]
        if slurm:  # one scancel for the whole array (and the resubmitted jobs)
            subprocess.call(["scancel", *sorted({job.job_id for job in slurm})])
        others = [job for job in jobs if job not in slurm]
        for job in others:
            job.cancel(check=False)
        deadline = time.time() + 15
        while others and time.time() < deadline and not all(job.done() for job in others):
            time.sleep(0.2)


# ---------------------------------------------------------------------------------- commands (tuning workers)


def run_command(arguments: list[str], folder: str, extra_env: dict[str, str] | None = None) -> int:
    """
    Run ``python ARGUMENTS`` (this process's interpreter) in ``folder`` (created), its output in ``folder/train.log``,
    with one thread; return its exit status. The tuning workers run through it on every backend; the command dies with
    the thread that runs this (a cancelled Ray task, an ended Slurm job).
    """
    command = [sys.executable, *arguments]
    path = Path(folder)
    path.mkdir(parents=True, exist_ok=True)
    env = single_thread_env(**(extra_env or {}))
    with open(path / "train.log", "w") as log:
        log.write("$ " + " ".join(command) + "\n")
        log.flush()
        process = subprocess.Popen(
            command,
            cwd=path,
            env=env,
            stdout=log,
            stderr=subprocess.STDOUT,
            start_new_session=True,
            preexec_fn=_die_with_parent(),
        )
        try:
            return process.wait()
        except BaseException:
            try:
                os.killpg(process.pid, signal.SIGKILL)
            except ProcessLookupError:
                pass
            process.wait()
            raise


#: Backend name -> class.
BACKENDS: dict[str, type[Backend]] = {"local": LocalBackend, "ray": RayBackend, "slurm": SlurmBackend}


def make_backend(name: str, **options: Any) -> Backend:
    """The backend ``name`` (``local``, ``ray`` or ``slurm``) built with ``options`` (its constructor's arguments)."""
    if name not in BACKENDS:
        raise BackendError(f"unknown backend {name!r}: expected one of {sorted(BACKENDS)}")
    return BACKENDS[name](**options)


# ---------------------------------------------------------------------------------- command line

#: Options of one backend only: argparse dest -> flag.
RAY_FLAGS = {
    "address": "--address",
    "cpus_per_run": "--cpus-per-run",
    "shared_log_dir": "--shared-log-dir",
    "scratch_dir": "--scratch-dir",
}
SLURM_FLAGS = {
    "slurm_partition": "--slurm-partition",
    "slurm_time": "--slurm-time",
    "slurm_cpus_per_task": "--slurm-cpus-per-task",
    "slurm_array_parallelism": "--slurm-array-parallelism",
    "slurm_folder": "--slurm-folder",
    "slurm_cluster": "--slurm-cluster",
}


def add_backend_arguments(parser: argparse.ArgumentParser) -> None:
    """The ``--backend`` option and the options of the Ray and Slurm backends (each refused with another backend)."""
    group = parser.add_argument_group("backend", "where the runs execute (default: processes on this machine)")
    group.add_argument("--backend", default="local", choices=sorted(BACKENDS), help="local (default), ray or slurm")
    group.add_argument("--retries", type=int, help="ray, slurm: restarts of a run whose worker, node or job died (default 2)")
    ray = parser.add_argument_group("ray backend (pip install 'ray[default]')")
    ray.add_argument(
        "--address", help="the Ray cluster: auto, HOST:PORT or ray://HOST:10001 (default: a local instance with --n-jobs CPUs)"
    )
    ray.add_argument("--cpus-per-run", type=int, help="CPUs each run reserves (default 1)")
    ray.add_argument(
        "--shared-log-dir",
        action="store_true",
        help="the log dir is on a filesystem every node mounts at the same path: workers write in place",
    )
    ray.add_argument("--scratch-dir", help="scratch folder on the worker nodes (default: their temporary directory)")
    slurm = parser.add_argument_group("slurm backend (pip install submitit; the log dir on the shared filesystem)")
    slurm.add_argument("--slurm-partition", help="sbatch --partition")
    slurm.add_argument("--slurm-time", help="sbatch --time of each task (default: twice the longest run's estimate)")
    slurm.add_argument("--slurm-cpus-per-task", type=int, help="sbatch --cpus-per-task (default 1)")
    slurm.add_argument("--slurm-array-parallelism", type=int, help="at most that many array tasks at once")
    slurm.add_argument("--slurm-folder", help="submitit's job folder, %%j the job id (default: <log-dir>/.submitit/%%j)")
    slurm.add_argument("--slurm-cluster", help=argparse.SUPPRESS)  # submitit's cluster: "local" runs without sbatch


def check_backend_arguments(args: argparse.Namespace) -> None:
    """Refuse an option of one backend given with another one.

    :raises BackendError: naming the option and the backend it belongs to
    """
    for flags, owner in ((RAY_FLAGS, "ray"), (SLURM_FLAGS, "slurm")):
        if args.backend == owner:
            continue
        for dest, flag in flags.items():
            if getattr(args, dest, None) not in (None, False):
                raise BackendError(f"{flag} is an option of --backend {owner}, not of --backend {args.backend}")
    if args.backend == "local" and args.retries is not None:
        raise BackendError("--retries is an option of --backend ray or slurm, not of --backend local")
    if args.cpus_per_run is not None and args.cpus_per_run < 1:
        raise BackendError(f"--cpus-per-run must be at least 1, got {args.cpus_per_run}")


def backend_from_arguments(args: argparse.Namespace, n_jobs: int) -> Backend:
    """The backend that the options of :func:`add_backend_arguments` describe (``n_jobs``: local processes or the CPUs
    of a local Ray instance)."""
    check_backend_arguments(args)
    retries = 2 if args.retries is None else args.retries
    if args.backend == "local":
        return LocalBackend(n_jobs)
    if args.backend == "ray":
        return RayBackend(
            address=args.address,
            n_jobs=n_jobs,
            cpus_per_run=args.cpus_per_run or 1,
            retries=retries,
            shared_log_dir=args.shared_log_dir,
            scratch_dir=args.scratch_dir,
        )
    return SlurmBackend(
        partition=args.slurm_partition,
        time=args.slurm_time,
        cpus_per_task=args.slurm_cpus_per_task or 1,
        array_parallelism=args.slurm_array_parallelism,
        folder=args.slurm_folder,
        retries=retries,
        cluster=args.slurm_cluster or "slurm",
    )
