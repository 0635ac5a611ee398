"""
The distributed backends on their real engines: Ray (a local cluster that these tests start, listening on 127.0.0.1
only) and Slurm through submitit's local executor (the same code path as on a cluster, without sbatch); the distributed
tuning with two zoo workers on one journal study.

Every run is a tiny Pendulum-v1 run (300 steps, a [16] network): the folders that Ray and Slurm leave must have the
local backend's layout and the same ``evaluations.npz`` (the zoo is deterministic on CPU with one thread). Faults are
real: the tests kill the process that runs a run (a Ray worker, a submitit job) and interrupt real drivers.

CI (``-m "not slow"``) runs the layout, retry, failure, tuning and error tests; the interrupted drivers, the driver that
starts its own Ray instance and tuning on Ray start more processes and are marked slow.
"""

from __future__ import annotations

import os

os.environ.setdefault("RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER", "0")  # read when Ray is imported: the cluster on 127.0.0.1

import io
import json
import logging
import re
import shlex
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import optuna
import pytest
import ray
import yaml

from sb3_t4.experiments import EnvBudget, Preset, Variant
from sb3_t4.experiments.__main__ import main
from sb3_t4.experiments.backends import BackendError, RayBackend, SlurmBackend, make_backend, parse_slurm_time
from sb3_t4.experiments.runner import DONE, RunSpec, plan, run_preset, single_thread_env

STEPS = 600  # three Pendulum episodes: the Monitor counts 200 and 400 steps while the run goes on
TINY_PARAMS = (("policy_kwargs", "dict(net_arch=[16])"), ("learning_starts", "100"), ("buffer_size", "1000"))
TINY = Preset(
    "tiny",
    "three tiny Pendulum-v1 runs; the zoo refuses the third one's hyperparameters",
    variants=(
        Variant("sac", "sac"),
        Variant("sac_t4", "sac_t4"),
        Variant("broken", "sac_t4", (("no_such_argument", "1"),)),
    ),
    envs=(EnvBudget("Pendulum-v1", steps=STEPS, eval_freq=200, eval_episodes=1, params=TINY_PARAMS),),
    seeds=(0,),
)
GOOD = TINY.select(variants=["sac", "sac_t4"])
#: The same sac run through the command line's quick preset (the folder differs by its preset only).
CLI_RUN = [
    "run",
    "--preset",
    "quick",
    "--variants",
    "sac",
    "--envs",
    "Pendulum-v1",
    "--seeds",
    "0",
    "--steps",
    str(STEPS),
    "--eval-freq",
    "200",
    "--eval-episodes",
    "1",
    "--progress-interval",
    "1",
    "--params",
    *(f"{key}:{value}" for key, value in TINY_PARAMS),
]
ENV = single_thread_env()


def spec_of(preset: Preset, variant: str) -> RunSpec:
    return next(spec for spec in plan(preset) if spec.variant.name == variant)


def cli_spec() -> RunSpec:
    from sb3_t4.experiments.presets import get_preset

    quick = get_preset("quick").select(
        variants=["sac"], envs=["Pendulum-v1"], seeds=[0], steps=STEPS, eval_freq=200, eval_episodes=1, params=TINY_PARAMS
    )
    return plan(quick)[0]


# ---------------------------------------------------------------------------------- helpers


def layout(folder: Path) -> set[str]:
    """A run folder's files, relative (TensorBoard event files by folder: their names hold a time, a host and a pid)."""
    names = set()
    for path in folder.rglob("*"):
        if path.is_file():
            relative = path.relative_to(folder)
            name = "events.out.tfevents.*" if relative.name.startswith("events.out.tfevents.") else relative.name
            names.add((relative.parent / name).as_posix())
    return names


def assert_same_run(folder: Path, reference: Path, spec: RunSpec) -> None:
    """``folder`` holds what the local backend left in ``reference``: the files, the evaluations, ``done.json``."""
    assert layout(folder) == layout(reference), folder
    evaluations = Path("zoo") / spec.variant.algo / f"{spec.env}_1" / "evaluations.npz"
    mine, theirs = np.load(folder / evaluations), np.load(reference / evaluations)
    assert list(mine["timesteps"]) == [200, 400, 600]
    for key in ("timesteps", "results", "ep_lengths"):
        np.testing.assert_array_equal(mine[key], theirs[key], err_msg=f"{folder}: {key}")
    record, expected = json.loads((folder / DONE).read_text()), json.loads((reference / DONE).read_text())
    assert {key: record[key] for key in spec.record()} == spec.record()
    assert record["command"] == expected["command"] and "torch" in record["versions"]


def zoo_processes(under: Path, algo: str | None = None) -> list[tuple[int, int]]:
    """(pid, parent pid) of the live zoo processes of ``algo`` (not the broken variant) whose working directory is ``under``
    or below it."""
    found = []
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            arguments = (entry / "cmdline").read_bytes().split(b"\0")
            if b"rl_zoo3.train" not in arguments or (algo is not None and algo.encode() not in arguments):
                continue
            if any(b"no_such_argument" in argument for argument in arguments):
                continue
            cwd = Path(os.readlink(entry / "cwd"))
            state, parent = (entry / "stat").read_text().rsplit(")", 1)[1].split()[:2]
        except OSError:
            continue
        if state != "Z" and (cwd == under or under in cwd.parents):
            found.append((int(entry.name), int(parent)))
    return found


def alive(pid: int) -> bool:
    try:
        return (Path("/proc") / str(pid) / "stat").read_text().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return False


def wait_for(condition: Callable[[], object], what: str, timeout: float = 180.0) -> object:
    deadline = time.time() + timeout
    while time.time() < deadline:
        value = condition()
        if value:
            return value
        time.sleep(0.1)
    raise AssertionError(f"timed out waiting for {what}")


def started(under: Path, algo: str) -> tuple[int, int] | None:
    """The zoo process of ``algo`` under ``under`` once its run is under way (its Monitor file exists)."""
    for pid, parent in zoo_processes(under, algo):
        try:
            cwd = Path(os.readlink(f"/proc/{pid}/cwd"))
        except OSError:
            continue
        if list(cwd.glob(f"zoo/{algo}/*_1/0.monitor.csv")):
            return pid, parent
    return None


def in_thread(preset: Preset, log_dir: Path, backend: object) -> tuple[threading.Thread, io.StringIO, dict]:
    """``run_preset`` on ``backend`` in a thread (the test kills things meanwhile)."""
    stream, out = io.StringIO(), {}

    def target() -> None:
        try:
            out["result"] = run_preset(preset, log_dir, progress_interval=1, stream=stream, backend=backend)
        except BaseException as error:  # reported by the test
            out["error"] = error

    thread = threading.Thread(target=target, daemon=True)
    thread.start()
    return thread, stream, out


def finish(thread: threading.Thread, out: dict, stream: io.StringIO) -> dict[str, list[str]]:
    thread.join(timeout=300)
    assert not thread.is_alive(), stream.getvalue()
    if "error" in out:
        raise AssertionError(stream.getvalue()) from out["error"]
    return out["result"]


def progress_moved_early(output: str, steps_per_run: int) -> bool:
    """Whether a progress line counted steps of running runs (more than the runs ended so far account for)."""
    ended = 0
    for line in output.splitlines():
        if re.search(r"seed \d+: (done|FAILED)", line):
            ended += 1
        match = re.search(r"steps (\d+)/", line)
        if match and int(match[1]) > ended * steps_per_run:
            return True
    return False


def assert_failed_with_log(log_dir: Path, output: str, result: dict[str, list[str]]) -> None:
    broken = spec_of(TINY, "broken").folder(log_dir)
    assert result["failed"] == [str(broken)]
    assert re.search(rf"broken Pendulum-v1 seed 0: FAILED \(exit 1 on .+, see {re.escape(str(broken))}/train.log\)", output)
    assert "no_such_argument" in (broken / "train.log").read_text()  # the zoo's error, brought back
    assert not (broken / DONE).exists()


def driver(*args: str, cwd: Path) -> subprocess.Popen:
    command = [sys.executable, "-m", "sb3_t4.experiments", *args]
    return subprocess.Popen(command, cwd=cwd, env=ENV, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)


def interrupt_then_resume(args: list[str], folder: Path, tmp_path: Path, note: str) -> str:
    """Start a driver, interrupt it once its zoo runs, check that nothing looks finished, then resume; the output."""
    first = driver(*args, cwd=tmp_path)
    zoo, _ = wait_for(lambda: started(folder, "sac"), "the zoo run to start")
    first.send_signal(signal.SIGINT)
    output, _ = first.communicate(timeout=120)
    assert first.returncode == 130, output
    assert f"interrupted: {note} (their runs restart cleanly next time)" in output
    wait_for(lambda: not alive(zoo), "the interrupted zoo process to end", timeout=30)
    assert not (folder / DONE).exists()
    assert not list(folder.parent.parent.parent.rglob(DONE))
    second = subprocess.run(
        [sys.executable, "-m", "sb3_t4.experiments", *args], cwd=tmp_path, env=ENV, capture_output=True, text=True, timeout=300
    )
    assert second.returncode == 0, second.stdout + second.stderr
    assert "1 runs, 0 finished before (skipped), 1 to run" in second.stdout
    assert "runs 1/1 done (0 running, 0 failed)" in second.stdout
    return second.stdout


# ---------------------------------------------------------------------------------- fixtures


@pytest.fixture(scope="module")
def local_runs(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The reference: the good runs through the local backend."""
    root = tmp_path_factory.mktemp("local")
    result = run_preset(GOOD, root, n_jobs=2, progress_interval=60, stream=io.StringIO())
    assert len(result["finished"]) == 2, result
    return root


@pytest.fixture(scope="module")
def ray_address() -> str:
    """A real local Ray cluster with 2 CPUs for this module; its GCS address."""
    context = ray.init(
        address="local", num_cpus=2, include_dashboard=False, log_to_driver=False, logging_level=logging.WARNING
    )
    yield context.address_info["gcs_address"]
    ray.shutdown()


# ---------------------------------------------------------------------------------- Ray


def test_ray_runs_like_local_retries_a_lost_worker_and_reports_a_failure(tmp_path, local_runs, ray_address):
    scratch = tmp_path / "scratch"
    backend = RayBackend(address=ray_address, cpus_per_run=1, retries=2, scratch_dir=str(scratch), report_interval=1.0)
    log_dir = tmp_path / "ray"
    thread, stream, out = in_thread(TINY, log_dir, backend)
    zoo, worker = wait_for(lambda: started(scratch, "sac_t4"), "sac_t4 to run on a Ray worker")
    os.kill(worker, signal.SIGKILL)  # the Ray worker process dies mid-run
    wait_for(lambda: not alive(zoo), "its zoo process to die with it", timeout=30)
    result = finish(thread, out, stream)
    output = stream.getvalue()

    assert sorted(result["finished"]) == sorted(str(spec.folder(log_dir)) for spec in plan(GOOD))
    assert "sac_t4 Pendulum-v1 seed 0: its worker was lost, restarted from scratch" in output
    assert "(attempt 2 of 3)" in output
    for spec in plan(GOOD):
        assert_same_run(spec.folder(log_dir), spec.folder(local_runs), spec)
    t4_log = (spec_of(TINY, "sac_t4").folder(log_dir) / "train.log").read_text()
    assert t4_log.count("$ ") == 1  # the retry's own log, from scratch
    assert_failed_with_log(log_dir, output, result)
    assert progress_moved_early(output, STEPS), output
    assert f"runs 3/3 done (0 running, 1 failed), steps {3 * STEPS}/{3 * STEPS}" in output
    assert list(scratch.iterdir()) == []  # the killed worker's scratch folder went with the retry
    assert not list(log_dir.rglob("*.incoming"))


@pytest.mark.slow
def test_ray_driver_interrupted_then_resumed_on_a_shared_log_dir(tmp_path, local_runs, ray_address):
    args = [*CLI_RUN, "--log-dir", str(tmp_path / "logs"), "--backend", "ray", "--address", ray_address, "--shared-log-dir"]
    spec = cli_spec()
    folder = spec.folder(tmp_path / "logs")
    output = interrupt_then_resume(args, folder, tmp_path, "cancelling the Ray tasks")
    assert "with the Ray cluster at" in output
    assert_same_run(folder, spec_of(TINY, "sac").folder(local_runs), spec)


@pytest.mark.slow
def test_ray_local_instance_from_the_command_line(tmp_path, local_runs):
    """Without --address the driver starts (and stops) its own Ray instance with --n-jobs CPUs."""
    args = [*CLI_RUN, "--log-dir", str(tmp_path / "logs"), "--backend", "ray", "--n-jobs", "1"]
    result = subprocess.run(
        [sys.executable, "-m", "sb3_t4.experiments", *args], cwd=tmp_path, env=ENV, capture_output=True, text=True, timeout=300
    )
    assert result.returncode == 0, result.stdout + result.stderr
    assert "connected to a local Ray instance: 1 node(s), 1 CPU(s)" in result.stdout
    spec = cli_spec()
    assert_same_run(spec.folder(tmp_path / "logs"), spec_of(TINY, "sac").folder(local_runs), spec)


# ---------------------------------------------------------------------------------- Slurm (submitit's local executor)


def test_slurm_runs_like_local_resubmits_a_lost_job_and_reports_a_failure(tmp_path, local_runs):
    backend = SlurmBackend(cluster="local", folder=tmp_path / "submitit" / "%j", retries=1, result_grace_s=1.0)
    log_dir = tmp_path / "slurm"
    thread, stream, out = in_thread(TINY, log_dir, backend)
    t4 = spec_of(TINY, "sac_t4").folder(log_dir)
    zoo, job = wait_for(lambda: started(t4, "sac_t4"), "sac_t4 to run in its job")
    os.kill(job, signal.SIGKILL)  # the job's process dies mid-run (as on a failed node)
    wait_for(lambda: not alive(zoo), "its zoo process to die with it", timeout=30)
    result = finish(thread, out, stream)
    output = stream.getvalue()

    assert sorted(result["finished"]) == sorted(str(spec.folder(log_dir)) for spec in plan(GOOD))
    assert re.search(r"sac_t4 Pendulum-v1 seed 0: job \d+ ended without a result, submitted again as job \d+", output)
    assert "(attempt 2 of 2)" in output
    for spec in plan(GOOD):
        assert_same_run(spec.folder(log_dir), spec.folder(local_runs), spec)
    assert (t4 / "train.log").read_text().count("$ ") == 1
    assert_failed_with_log(log_dir, output, result)
    assert progress_moved_early(output, STEPS), output
    assert "submitted 3 array task(s) as job" in output


@pytest.mark.slow
def test_slurm_driver_interrupted_then_resumed(tmp_path, local_runs):
    args = [*CLI_RUN, "--log-dir", str(tmp_path / "logs"), "--backend", "slurm", "--slurm-cluster", "local"]
    args += ["--slurm-folder", str(tmp_path / "submitit" / "%j"), "--slurm-time", "0:30:00"]
    spec = cli_spec()
    folder = spec.folder(tmp_path / "logs")
    output = interrupt_then_resume(args, folder, tmp_path, "cancelling the Slurm jobs")
    assert "--time 0-00:30:00" in output
    assert_same_run(folder, spec_of(TINY, "sac").folder(local_runs), spec)


# ---------------------------------------------------------------------------------- errors before anything runs


def run_cli(tmp_path: Path, *args: str) -> int:
    return main(
        ["run", "--preset", "quick", "--variants", "sac", "--envs", "Pendulum-v1", "--log-dir", str(tmp_path / "x"), *args]
    )


@pytest.mark.parametrize(
    "args, message",
    [
        (["--backend", "ray", "--address", "127.0.0.1:1"], "cannot reach the Ray cluster at 127.0.0.1:1"),
        (["--backend", "ray", "--address", "head-node"], "--address must be auto, HOST:PORT or ray://HOST:PORT"),
        (["--backend", "ray", "--cpus-per-run", "0"], "--cpus-per-run must be at least 1, got 0"),
        (["--backend", "ray", "--cpus-per-run", "3", "--n-jobs", "2"], "does not fit a local Ray instance"),
        (
            ["--backend", "ray", "--slurm-partition", "cpu"],
            "--slurm-partition is an option of --backend slurm, not of --backend ray",
        ),
        (["--slurm-time", "1:00:00"], "--slurm-time is an option of --backend slurm, not of --backend local"),
        (["--backend", "slurm", "--address", "auto"], "--address is an option of --backend ray, not of --backend slurm"),
        (["--retries", "1"], "--retries is an option of --backend ray or slurm"),
        (["--backend", "slurm", "--slurm-cluster", "local", "--slurm-time", "soon"], "--slurm-time must be MM"),
        (["--backend", "slurm"], "needs sbatch on the PATH"),
    ],
)
def test_bad_backend_options_are_one_line_errors_before_anything_runs(tmp_path, capsys, args, message):
    if "needs sbatch" in message and any(Path(p, "sbatch").exists() for p in os.environ.get("PATH", "").split(":")):
        pytest.skip("sbatch is installed here")
    assert run_cli(tmp_path, *args) == 2
    error = capsys.readouterr().err.strip()
    assert message in error and len(error.splitlines()) == 1, error
    assert not (tmp_path / "x").exists()


def test_unknown_backend_and_missing_extras(tmp_path, capsys, monkeypatch):
    with pytest.raises(SystemExit) as exit_:
        run_cli(tmp_path, "--backend", "spark")
    assert exit_.value.code == 2 and "invalid choice: 'spark'" in capsys.readouterr().err
    with pytest.raises(BackendError, match="unknown backend 'spark'"):
        make_backend("spark")
    monkeypatch.setitem(sys.modules, "ray", None)  # as if Ray were not installed
    monkeypatch.setitem(sys.modules, "submitit", None)
    for args, install in (
        (["--backend", "ray"], "pip install 'ray[default]'"),
        (["--backend", "slurm", "--slurm-cluster", "local"], "pip install submitit"),
    ):
        assert run_cli(tmp_path, *args) == 2
        error = capsys.readouterr().err.strip()
        assert install in error and len(error.splitlines()) == 1, error


def test_slurm_time_forms():
    assert parse_slurm_time("90") == 90 and parse_slurm_time("1:30") == 2 and parse_slurm_time("02:00:00") == 120
    assert parse_slurm_time("1-00") == 1440 and parse_slurm_time("1-02:30") == 1590 and parse_slurm_time("2-0:0:30") == 2881
    for bad in ("0", "0:00:00", "1h", "1:2:3:4", ""):
        with pytest.raises(BackendError, match="--slurm-time"):
            parse_slurm_time(bad)


def test_dry_run_starts_no_engine(tmp_path, capsys):
    assert run_cli(tmp_path, "--backend", "ray", "--address", "127.0.0.1:1", "--dry-run") == 0
    output = capsys.readouterr().out
    assert "with the Ray cluster at 127.0.0.1:1" in output and "rl_zoo3.train --algo sac" in output


# ---------------------------------------------------------------------------------- tuning


def test_tune_two_workers_share_one_journal_study_and_retrain(tmp_path):
    args = ["tune", "--algo", "sac_t4", "--env", "Pendulum-v1", "--workers", "2", "--n-trials", "2", "--steps", "200"]
    args += ["--eval-episodes", "1", "--params", "learning_starts:150", "--log-dir", "tune", "--progress-interval", "5"]
    result = subprocess.run(
        [sys.executable, "-m", "sb3_t4.experiments", *args], cwd=tmp_path, env=ENV, capture_output=True, text=True, timeout=300
    )
    assert result.returncode == 0, result.stdout + result.stderr
    journal = tmp_path / "tune" / "sac_t4-Pendulum-v1" / "study.log"
    from optuna.storages.journal import JournalFileBackend

    study = optuna.load_study(
        study_name="sac_t4-Pendulum-v1", storage=optuna.storages.JournalStorage(JournalFileBackend(str(journal)))
    )
    complete = [trial for trial in study.trials if trial.state == optuna.trial.TrialState.COMPLETE]
    assert len(complete) == 4 and [trial.number for trial in study.trials] == [0, 1, 2, 3, 4]
    assert study.trials[0].state == optuna.trial.TrialState.FAIL and "placeholder" in study.trials[0].user_attrs
    for worker, seed in ((0, 1), (1, 2)):
        log = (tmp_path / "tune" / "sac_t4-Pendulum-v1" / f"worker_{worker}" / "train.log").read_text()
        assert f"--seed {seed}" in log.splitlines()[0] and "-optimize" in log
    best = study.best_trial
    assert f"best trial {best.number}: value {best.value}" in result.stdout
    assert f"learning_rate: {best.params['learning_rate']}" in result.stdout
    line = next(line for line in result.stdout.splitlines() if "retrain it: " in line)
    command = shlex.split(line.split("retrain it: ", 1)[1])
    assert command[:3] == ["python", "-m", "rl_zoo3.train"] and command[command.index("--trial-id") + 1] == str(best.number)
    retrain = subprocess.run(
        [sys.executable, *command[1:], "-n", "200", "--eval-freq", "-1", "-f", "retrain"],
        cwd=tmp_path,
        env=ENV,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert retrain.returncode == 0, retrain.stdout[-3000:] + retrain.stderr[-3000:]
    assert "Loading from Optuna study" in retrain.stdout
    config = yaml.load(
        (tmp_path / "retrain" / "sac_t4" / "Pendulum-v1_1" / "Pendulum-v1" / "config.yml").read_text(),
        Loader=yaml.UnsafeLoader,
    )
    assert config["learning_rate"] == pytest.approx(best.params["learning_rate"])
    assert config["lambda_"] == pytest.approx(best.params["lambda_"]) and config["learning_starts"] == 150


def test_retrain_command_of_trial_zero_passes_its_parameters():
    from sb3_t4.experiments.tune import retrain_command

    trial = optuna.trial.create_trial(
        params={
            "one_minus_gamma": 0.01,
            "batch_size_pow": 7,
            "learning_rate": 1e-3,
            "train_freq": 2,
            "tau": 0.01,
            "net_arch": "small",
        },
        distributions={
            "one_minus_gamma": optuna.distributions.FloatDistribution(1e-4, 0.03, log=True),
            "batch_size_pow": optuna.distributions.IntDistribution(2, 11),
            "learning_rate": optuna.distributions.FloatDistribution(1e-5, 0.002, log=True),
            "train_freq": optuna.distributions.IntDistribution(1, 10),
            "tau": optuna.distributions.FloatDistribution(0.001, 0.08, log=True),
            "net_arch": optuna.distributions.CategoricalDistribution(["small", "medium", "big"]),
        },
        value=1.0,
    )
    command = retrain_command("sac_t4", "Pendulum-v1", "s.log", "s", trial)
    assert "--trial-id" not in command
    assert "batch_size:128" in command and "gradient_steps:2" in command and "policy_kwargs:dict(net_arch=[64,64])" in command
    assert any(part.startswith("gamma:0.99") for part in command)


@pytest.mark.slow
def test_tune_on_ray(tmp_path):
    args = ["tune", "--algo", "sac_t4", "--env", "Pendulum-v1", "--workers", "2", "--n-trials", "1", "--steps", "200"]
    args += ["--eval-episodes", "1", "--params", "learning_starts:150", "--log-dir", "tune", "--backend", "ray"]
    result = subprocess.run(
        [sys.executable, "-m", "sb3_t4.experiments", *args], cwd=tmp_path, env=ENV, capture_output=True, text=True, timeout=300
    )
    assert result.returncode == 0, result.stdout + result.stderr
    assert "workers 2/2 done, trials: 2 complete" in result.stdout and "--trial-id" in result.stdout
