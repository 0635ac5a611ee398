"""
The benchmark runner: every (variant, env, seed) of a preset as one ``python -m rl_zoo3.train`` subprocess.

Layout under ``log_dir`` (one folder per run, keyed by preset, variant, env and seed)::

    <log_dir>/<preset>/<variant>/<env>/seed_<seed>/
        train.log                    the zoo's stdout and stderr
        hyperparams.yml              (the zoo's own one-step algorithms) the YAML entry passed with -conf
        zoo/<algo>/<env>_1/          RL Zoo's own run folder: evaluations.npz, 0.monitor.csv, <env>/config.yml, ...
        tb/<env>/<Class>_1/          TensorBoard (train/trace_length, train/trace_coef, train/disagreement, ...)
        done.json                    written last, after the zoo exited with status 0: the run is finished

Resuming: a run folder with ``done.json`` is skipped (if its recorded spec matches); one without it (an interrupted
or failed run) is deleted and the run restarts from scratch. Workers are plain subprocesses (``--n-jobs``), each with
``OMP_NUM_THREADS=1`` (and ``MKL_NUM_THREADS=1``): small MLPs run fastest on one thread, and several threads per
process on a shared CPU slow training down by an order of magnitude.

Where the runs execute is a backend (:mod:`sb3_t4.experiments.backends`, driven by
:func:`sb3_t4.experiments.grid.run_preset`): this machine's process pool (the default), Ray tasks or a Slurm job array.
Every backend executes a run the same way (:func:`prepare_folder`, the zoo command of
:meth:`RunSpec.command` with one thread, :func:`done_record` and :func:`write_done` on success; :func:`execute_run`
does all of it where a remote worker runs it), so the folders and ``analyze`` cannot tell the backends apart.
"""

from __future__ import annotations

import dataclasses
import json
import os
import platform
import shutil
import signal
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any, TextIO

import yaml

from sb3_t4.experiments.presets import EnvBudget, Preset, Variant, runs_of
from sb3_t4.operators import TRACE_ARGUMENTS
from sb3_t4.reporting import hardware, versions

__all__ = [
    "Job",
    "RunResult",
    "RunSpec",
    "baseline_config",
    "done_record",
    "execute_run",
    "is_zoo_baseline",
    "parent_death_kill",
    "plan",
    "prepare_folder",
    "versions",
    "write_done",
]

#: The trace arguments' keys in a YAML entry (``disagreement``: sb3_t4 0.1.0's key for T4's proxy).
TRACE_KEYS = (*(name for name, _, _ in TRACE_ARGUMENTS), "disagreement")
DONE = "done.json"


@dataclasses.dataclass(frozen=True)
class RunSpec:
    """One training run: a variant of a preset on one env with one seed."""

    preset: str
    variant: Variant
    budget: EnvBudget
    seed: int

    @property
    def env(self) -> str:
        return self.budget.env

    def folder(self, log_dir: str | Path) -> Path:
        return Path(log_dir) / self.preset / self.variant.name / self.env / f"seed_{self.seed}"

    def params(self) -> list[tuple[str, str]]:
        """``-params`` overrides: the env's, then the variant's (later keys win, as in RL Zoo)."""
        merged = dict(self.budget.params)
        merged.update(dict(self.variant.params))
        return list(merged.items())

    def record(self) -> dict[str, Any]:
        """What identifies the run (compared on resume) and what the analysis reads."""
        return {
            "preset": self.preset,
            "variant": self.variant.name,
            "label": self.variant.display,
            "algo": self.variant.algo,
            "env": self.env,
            "seed": self.seed,
            "steps": self.budget.steps,
            "eval_freq": self.budget.eval_freq,
            "eval_episodes": self.budget.eval_episodes,
            "params": dict(self.params()),
        }

    def command(self, folder: Path) -> list[str]:
        """The ``python -m rl_zoo3.train`` command line of this run (paths relative to ``folder``)."""
        command = [sys.executable, "-m", "rl_zoo3.train", "--algo", self.variant.algo, "--env", self.env]
        command += ["-n", str(self.budget.steps), "--seed", str(self.seed), "-f", "zoo", "-tb", "tb"]
        command += ["--eval-freq", str(self.budget.eval_freq), "--eval-episodes", str(self.budget.eval_episodes)]
        command += ["--n-eval-envs", "1", "--num-threads", "1"]
        if is_zoo_baseline(self.variant.algo):
            command += ["-conf", "hyperparams.yml"]
        params = self.params()
        if params:
            command += ["-params", *(f"{key}:{value}" for key, value in params)]
        return command


def is_zoo_baseline(algo: str) -> bool:
    """Whether ``algo`` is one of the zoo's own one-step algorithms that sb3_t4 has a backbone for (``sac``, ``dqn``, ...)."""
    from sb3_t4.zoo.algorithms import BACKBONES

    return algo in BACKBONES


def baseline_config(algo: str, env: str) -> dict[str, Any]:
    """
    The YAML entry of a one-step baseline (``sac``, ``td3``, ``dqn``, ``qrdqn``): sb3_t4's ``<algo>_t4.yml`` entry
    for ``env`` (or its ``default``) with the trace keys removed, so that the baseline and the multi-step variants
    share every other hyperparameter (for Pendulum-v1 this is exactly the zoo's own ``sac.yml`` entry).
    """
    from sb3_t4.zoo import hyperparams_path

    with open(hyperparams_path(f"{algo}_t4")) as file:
        config = yaml.safe_load(file)
    entry = dict(config.get(env, config["default"]))
    return {env: {key: value for key, value in entry.items() if key not in TRACE_KEYS}}


def plan(preset: Preset) -> list[RunSpec]:
    return [RunSpec(preset.name, variant, budget, seed) for variant, budget, seed in runs_of(preset)]


def zoo_run_folder(folder: Path, spec: RunSpec) -> Path:
    return folder / "zoo" / spec.variant.algo / f"{spec.env}_1"


def monitor_steps(folder: Path, spec: RunSpec) -> int:
    """Environment steps of finished episodes so far (the training Monitor's ``l`` column)."""
    path = zoo_run_folder(folder, spec) / "0.monitor.csv"
    try:
        with open(path) as file:
            lines = file.read().splitlines()[2:]
        return sum(int(float(line.split(",")[1])) for line in lines if line.count(",") >= 2)
    except (OSError, ValueError, IndexError):
        return 0


def is_done(folder: Path, spec: RunSpec) -> bool:
    path = folder / DONE
    if not path.is_file():
        return False
    with open(path) as file:
        record = json.load(file)
    same = {key: record.get(key) for key in spec.record()} == spec.record()
    if not same:
        raise RuntimeError(
            f"{folder} was finished with another spec ({record.get('steps')} steps, params {record.get('params')}); "
            "remove it or use another --log-dir"
        )
    return True


def prepare_folder(spec: RunSpec, folder: Path) -> None:
    """An empty run folder for ``spec`` (a leftover of an interrupted or failed run is deleted), with ``hyperparams.yml``
    for the zoo's own one-step algorithms."""
    if folder.exists():
        shutil.rmtree(folder)
    folder.mkdir(parents=True)
    if is_zoo_baseline(spec.variant.algo):
        with open(folder / "hyperparams.yml", "w") as file:
            yaml.safe_dump(baseline_config(spec.variant.algo, spec.env), file)


def succeeded(folder: Path, spec: RunSpec, returncode: int | None) -> bool:
    """Whether the zoo exited with status 0 and left its evaluations."""
    return returncode == 0 and (zoo_run_folder(folder, spec) / "evaluations.npz").is_file()


def done_record(spec: RunSpec, command: list[str], wall_time_s: float) -> dict[str, Any]:
    """The content of ``done.json``: the spec's record, the command, the wall time, and the versions and hardware of the
    machine that ran it (call it there)."""
    record = spec.record()
    record.update(
        command=" ".join(command[1:]).replace(sys.executable, "python"),
        wall_time_s=round(wall_time_s, 1),
        finished=time.strftime("%Y-%m-%d %H:%M:%S"),
        versions=versions(),
        hardware=hardware(),
    )
    return record


def write_done(folder: Path, record: dict[str, Any]) -> None:
    """Write ``done.json`` atomically (a temporary file renamed): the last file of a finished run."""
    temporary = folder / (DONE + ".tmp")
    with open(temporary, "w") as file:
        json.dump(record, file, indent=1)
    os.replace(temporary, folder / DONE)


def single_thread_env(**extra: str) -> dict[str, str]:
    """This process's environment for a child run: one BLAS / OpenMP thread, Python warnings off, plus ``extra``."""
    return dict(os.environ, OMP_NUM_THREADS="1", MKL_NUM_THREADS="1", PYTHONWARNINGS="ignore", **extra)


def parent_death_kill() -> Callable[[], None] | None:
    """
    A ``preexec_fn`` that makes the child receive SIGKILL when the thread that started it dies (Linux's
    ``PR_SET_PDEATHSIG``), or None where that is unavailable. Remote workers start the zoo with it, so that a worker
    killed by its engine (a cancelled Ray task, a Slurm job ended) takes its zoo process along instead of leaving it
    writing into a folder that a retry reuses. ``prctl`` is looked up here, in the parent: the child only calls it.
    """
    if not sys.platform.startswith("linux"):
        return None
    try:
        import ctypes

        prctl = ctypes.CDLL(None, use_errno=True).prctl
    except (OSError, AttributeError):
        return None
    prctl.restype = ctypes.c_int
    prctl.argtypes = [ctypes.c_int, ctypes.c_ulong, ctypes.c_ulong, ctypes.c_ulong, ctypes.c_ulong]
    parent = os.getpid()

    def preexec() -> None:
        prctl(1, signal.SIGKILL, 0, 0, 0)  # 1: PR_SET_PDEATHSIG
        if os.getppid() != parent:  # the parent died before the call
            os._exit(1)

    return preexec


class Job:
    def __init__(self, spec: RunSpec, folder: Path, extra_env: dict[str, str], die_with_parent: bool = False):
        self.spec, self.folder = spec, folder
        prepare_folder(spec, folder)
        self.command = spec.command(folder)
        env = single_thread_env(**extra_env)
        self.log: TextIO = open(folder / "train.log", "w")
        self.log.write("$ " + " ".join(self.command) + "\n")
        self.log.flush()
        self.start = time.time()
        self.record: dict[str, Any] | None = None
        self.process = subprocess.Popen(
            self.command,
            cwd=folder,
            env=env,
            stdout=self.log,
            stderr=subprocess.STDOUT,
            start_new_session=True,
            preexec_fn=parent_death_kill() if die_with_parent else None,
        )

    def finish(self, write: bool = True) -> bool:
        """Close the log; on success keep the ``done.json`` record and (``write``) write it. True when the run succeeded."""
        self.log.close()
        ok = succeeded(self.folder, self.spec, self.process.returncode)
        if ok:
            self.record = done_record(self.spec, self.command, time.time() - self.start)
            if write:
                write_done(self.folder, self.record)
        return ok

    def stop(self) -> None:
        if self.process.poll() is None:
            try:
                os.killpg(self.process.pid, signal.SIGTERM)
                self.process.wait(timeout=10)
            except (ProcessLookupError, subprocess.TimeoutExpired):
                try:
                    os.killpg(self.process.pid, signal.SIGKILL)
                except ProcessLookupError:
                    pass
        self.log.close()


@dataclasses.dataclass(frozen=True)
class RunResult:
    """What the execution of one run reports to the driver, from wherever it ran."""

    returncode: int
    ok: bool
    wall_time_s: float
    host: str
    #: the ``done.json`` content (None when the run failed)
    record: dict[str, Any] | None = None


def execute_run(
    spec: RunSpec,
    folder: Path,
    extra_env: dict[str, str] | None = None,
    report: Callable[[int], None] | None = None,
    report_interval: float = 5.0,
    write: bool = True,
) -> RunResult:
    """
    Execute one run to its end where this is called (a Ray task, a Slurm job): an empty ``folder``, the zoo command with
    one thread, then, on success, ``done.json`` (when ``write``; otherwise the record travels in the result). An
    exception here (a cancellation, a signal) stops the zoo first; so does the death of this thread.

    :param report: called about every ``report_interval`` seconds with the run's env steps so far (the Monitor CSV)
    :return: the exit status, whether the run succeeded, its wall time, the host and the ``done.json`` record
    """
    job = Job(spec, folder, extra_env or {}, die_with_parent=True)
    last = time.time()
    try:
        while job.process.poll() is None:
            time.sleep(0.5)
            if report is not None and time.time() - last >= report_interval:
                last = time.time()
                report(min(monitor_steps(folder, spec), spec.budget.steps))
    except BaseException:
        job.stop()
        raise
    ok = job.finish(write=write)
    return RunResult(
        returncode=int(job.process.returncode),
        ok=ok,
        wall_time_s=round(time.time() - job.start, 1),
        host=platform.node(),
        record=job.record,
    )
