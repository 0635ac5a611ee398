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
from pathlib import Path
from typing import Any, TextIO

import yaml

from sb3_t4.experiments.presets import EnvBudget, Preset, Variant, runs_of

__all__ = ["RunSpec", "baseline_config", "is_zoo_baseline", "plan", "run_preset", "versions"]

TRACE_KEYS = ("operator", "cap_length", "lambda_", "disagreement")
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
    The YAML entry of a one-step baseline (``sac``, ``td3``, ``dqn``, ``qrdqn``): sb3_t4's ``<algo>_t4.yml`` entry for ``env`` (or its
    ``default``) with the trace keys removed, so that the baseline and the multi-step variants share every other
    hyperparameter (for Pendulum-v1 this is exactly the zoo's own ``sac.yml`` entry).
    """
    from sb3_t4.zoo import hyperparams_path

    with open(hyperparams_path(f"{algo}_t4")) as file:
        config = yaml.safe_load(file)
    entry = dict(config.get(env, config["default"]))
    return {env: {key: value for key, value in entry.items() if key not in TRACE_KEYS}}


def plan(preset: Preset) -> list[RunSpec]:
    return [RunSpec(preset.name, variant, budget, seed) for variant, budget, seed in runs_of(preset)]


def versions() -> dict[str, str]:
    """Versions of Python and the packages a benchmark depends on."""
    from importlib import metadata

    found = {"python": platform.python_version()}
    for package in ("sb3_t4", "stable-baselines3", "rl_zoo3", "torch", "gymnasium", "mujoco", "numpy", "rliable"):
        try:
            found[package] = metadata.version(package)
        except metadata.PackageNotFoundError:
            pass
    return found


def hardware() -> str:
    """CPU model and core count (``/proc/cpuinfo`` where available)."""
    model = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo") as file:
            for line in file:
                if line.startswith("model name"):
                    model = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    return f"{model}, {os.cpu_count()} CPU(s), {platform.system()} {platform.release()}"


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


class _Job:
    def __init__(self, spec: RunSpec, folder: Path, extra_env: dict[str, str]):
        self.spec, self.folder = spec, folder
        if folder.exists():  # interrupted or failed before: start clean
            shutil.rmtree(folder)
        folder.mkdir(parents=True)
        if is_zoo_baseline(spec.variant.algo):
            with open(folder / "hyperparams.yml", "w") as file:
                yaml.safe_dump(baseline_config(spec.variant.algo, spec.env), file)
        self.command = spec.command(folder)
        env = dict(os.environ, OMP_NUM_THREADS="1", MKL_NUM_THREADS="1", PYTHONWARNINGS="ignore", **extra_env)
        self.log: TextIO = open(folder / "train.log", "w")
        self.log.write("$ " + " ".join(self.command) + "\n")
        self.log.flush()
        self.start = time.time()
        self.process = subprocess.Popen(
            self.command, cwd=folder, env=env, stdout=self.log, stderr=subprocess.STDOUT, start_new_session=True
        )

    def finish(self) -> bool:
        """Close the log; on success write ``done.json``. True when the run succeeded."""
        self.log.close()
        code = self.process.returncode
        run = zoo_run_folder(self.folder, self.spec)
        ok = code == 0 and (run / "evaluations.npz").is_file()
        if ok:
            record = self.spec.record()
            record.update(
                command=" ".join(self.command[1:]).replace(sys.executable, "python"),
                wall_time_s=round(time.time() - self.start, 1),
                finished=time.strftime("%Y-%m-%d %H:%M:%S"),
                versions=versions(),
                hardware=hardware(),
            )
            temporary = self.folder / (DONE + ".tmp")
            with open(temporary, "w") as file:
                json.dump(record, file, indent=1)
            os.replace(temporary, self.folder / DONE)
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


def _format_time(seconds: float) -> str:
    seconds = max(0, round(seconds))
    return f"{seconds // 3600:d}:{seconds % 3600 // 60:02d}:{seconds % 60:02d}"


def run_preset(
    preset: Preset,
    log_dir: str | Path = "logs/benchmark",
    n_jobs: int = 1,
    progress_interval: float = 15.0,
    stream: TextIO | None = None,
    dry_run: bool = False,
    extra_env: dict[str, str] | None = None,
) -> dict[str, list[str]]:
    """
    Run every (variant, env, seed) of ``preset`` not finished yet, ``n_jobs`` at a time.

    :param log_dir: root of the run folders (see the module docstring for the layout)
    :param n_jobs: parallel worker processes
    :param progress_interval: seconds between two progress lines (runs done, steps, elapsed, estimated time left)
    :param stream: where progress goes (default ``sys.stdout``)
    :param dry_run: only print the plan (the zoo commands) and what would be skipped
    :return: ``{"skipped": [...], "finished": [...], "failed": [...]}`` (run folders)
    """
    stream = stream or sys.stdout
    log_dir = Path(log_dir)
    specs = plan(preset)
    result: dict[str, list[str]] = {"skipped": [], "finished": [], "failed": []}
    todo = []
    for spec in specs:
        folder = spec.folder(log_dir)
        if is_done(folder, spec):
            result["skipped"].append(str(folder))
        else:
            todo.append(spec)
    total_steps = sum(spec.budget.steps for spec in todo)
    print(
        f"[benchmark] preset {preset.name}: {len(specs)} runs, {len(result['skipped'])} finished before (skipped), "
        f"{len(todo)} to run ({total_steps} env steps) with {n_jobs} worker(s) in {log_dir}",
        file=stream,
        flush=True,
    )
    if dry_run:
        for spec in todo:
            print("  " + " ".join(spec.command(spec.folder(log_dir))[1:]), file=stream)
        return result

    queue = list(todo)
    running: list[_Job] = []
    done_steps, start, last = 0, time.time(), 0.0
    try:
        while queue or running:
            while queue and len(running) < n_jobs:
                spec = queue.pop(0)
                running.append(_Job(spec, spec.folder(log_dir), extra_env or {}))
            time.sleep(0.5)
            for job in list(running):
                if job.process.poll() is None:
                    continue
                running.remove(job)
                ok = job.finish()
                done_steps += job.spec.budget.steps
                result["finished" if ok else "failed"].append(str(job.folder))
                status = "done" if ok else f"FAILED (exit {job.process.returncode}, see {job.folder / 'train.log'})"
                print(
                    f"[benchmark] {job.spec.variant.name} {job.spec.env} seed {job.spec.seed}: {status} "
                    f"in {_format_time(time.time() - job.start)}",
                    file=stream,
                    flush=True,
                )
            now = time.time()
            if now - last >= progress_interval or not (queue or running):
                last = now
                current = done_steps + sum(min(monitor_steps(job.folder, job.spec), job.spec.budget.steps) for job in running)
                elapsed = now - start
                left = (total_steps - current) * elapsed / current if current > 0 else float("nan")
                n_done = len(result["finished"]) + len(result["failed"])
                print(
                    f"[benchmark] runs {n_done}/{len(todo)} done ({len(running)} running, {len(result['failed'])} failed), "
                    f"steps {current}/{total_steps} ({100 * current / max(total_steps, 1):.0f}%), "
                    f"elapsed {_format_time(elapsed)}, left ~{_format_time(left) if left == left else '?'}",
                    file=stream,
                    flush=True,
                )
    except KeyboardInterrupt:
        print("[benchmark] interrupted: stopping the workers (their runs restart cleanly next time)", file=stream)
        for job in running:
            job.stop()
        raise
    return result
