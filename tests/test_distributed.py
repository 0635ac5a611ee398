"""
The distributed backends on their real engines: Ray (a local cluster that these tests start, listening on 127.0.0.1
only) and Slurm through submitit's local executor (the same code path as on a cluster, without sbatch); the distributed
tuning with two zoo workers on one journal study.

Every run is a tiny Pendulum-v1 run (300 steps, a [16] network): the folders that Ray and Slurm leave must have the
local backend's layout and the same ``evaluations.npz`` (the zoo is deterministic on CPU with one thread). Faults are
real: the tests kill the process that runs a run (a Ray worker, a submitit job) and interrupt real drivers.

Clusters of real ``ray start`` nodes (one CPU each, on this machine, with a token file of the test's own) check what a
local instance cannot: that a run holds its CPU until it ends, that the loss of a worker node costs a retry only, that a
driver without the cluster's token stops with one line, and that the cluster page's commands (docs/guide/cluster.rst)
make a cluster the driver joins.

CI (``-m "not slow"``) runs the layout, retry, failure, progress-actor, refused-token, tuning (two drivers on one study
included) and error tests; the interrupted drivers, the drivers sharing a log dir, the driver that starts its own Ray
instance, tuning on Ray and the two-node clusters start more processes and are marked slow.
"""

from __future__ import annotations

import os

os.environ.setdefault("RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER", "0")  # read when Ray is imported: the cluster on 127.0.0.1

import contextlib
import io
import json
import logging
import re
import secrets
import shlex
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable, Iterable, Iterator
from pathlib import Path

import numpy as np
import optuna
import pytest
import ray
import yaml

from sb3_t4.experiments import EnvBudget, Preset, Variant
from sb3_t4.experiments.__main__ import main
from sb3_t4.experiments.backends import BackendError, RayBackend, SlurmBackend, make_backend, parse_slurm_time
from sb3_t4.experiments.backends.core import run_key
from sb3_t4.experiments.grid import run_preset
from sb3_t4.experiments.runner import DONE, RunSpec, plan, single_thread_env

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
#: The good runs, fifteen episodes each: long enough to be held mid-run while the progress actor is lost and remade.
LONG = GOOD.select(steps=3000, eval_freq=1500)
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
    assert list(mine["timesteps"]) == list(range(spec.budget.eval_freq, spec.budget.steps + 1, spec.budget.eval_freq))
    for key in ("timesteps", "results", "ep_lengths"):
        np.testing.assert_array_equal(mine[key], theirs[key], err_msg=f"{folder}: {key}")
    record, expected = json.loads((folder / DONE).read_text()), json.loads((reference / DONE).read_text())
    assert {key: record[key] for key in spec.record()} == spec.record()
    assert record["command"] == expected["command"] and "torch" in record["versions"]


def zoo_processes(under: Path, algo: str | None = None, include_broken: bool = False) -> list[tuple[int, int]]:
    """
    (pid, parent pid) of the live zoo runs of ``algo`` (not the broken variant, unless ``include_broken``) whose working
    directory is ``under`` or below it. A zoo process whose parent is one is left out: a zoo process forks now and then
    (a child that runs a command), and until the child's exec it shows its parent's command line.
    """
    found = []
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            arguments = (entry / "cmdline").read_bytes().split(b"\0")
            if b"rl_zoo3.train" not in arguments or (algo is not None and algo.encode() not in arguments):
                continue
            if not include_broken and any(b"no_such_argument" in argument for argument in arguments):
                continue
            cwd = Path(os.readlink(entry / "cwd"))
            state, parent = (entry / "stat").read_text().rsplit(")", 1)[1].split()[:2]
        except OSError:
            continue
        if state != "Z" and (cwd == under or under in cwd.parents):
            found.append((int(entry.name), int(parent)))
    pids = {pid for pid, _ in found}
    return [(pid, parent) for pid, parent in found if parent not in pids]


def alive(pid: int) -> bool:
    try:
        return (Path("/proc") / str(pid) / "stat").read_text().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return False


def wait_for(
    condition: Callable[[], object],
    what: str,
    timeout: float = 180.0,
    driver: tuple[threading.Thread, io.StringIO, dict] | None = None,
) -> object:
    """Poll ``condition`` until it holds. With ``driver`` (what :func:`in_thread` returns), a driver that has ended or
    failed meanwhile stops the wait at once, and any failure says what the driver printed."""
    deadline = time.time() + timeout
    while time.time() < deadline:
        value = condition()
        if value:
            return value
        if driver is not None and not driver[0].is_alive():
            break
        time.sleep(0.1)
    if driver is None:
        raise AssertionError(f"timed out waiting for {what}")
    thread, stream, out = driver
    state = "running" if thread.is_alive() else f"ended ({out.get('error')!r})" if "error" in out else "ended"
    raise AssertionError(f"no {what}; the driver {state}, its output:\n{stream.getvalue()[-3000:]}")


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


def finished_driver(args: list[str], cwd: Path) -> subprocess.CompletedProcess:
    """``python -m sb3_t4.experiments ARGS`` in ``cwd``, run to its end (5 minutes at most), its output captured."""
    command = [sys.executable, "-m", "sb3_t4.experiments", *args]
    return subprocess.run(command, cwd=cwd, env=ENV, capture_output=True, text=True, timeout=300)


def interrupt_then_resume(args: list[str], folder: Path, tmp_path: Path, note: str) -> str:
    """Start a driver, interrupt it once its zoo runs, check that nothing looks finished, then resume; the output."""
    first = driver(*args, cwd=tmp_path)
    zoo, _ = wait_for(lambda: started(folder, "sac"), "the zoo run to start")
    first.send_signal(signal.SIGINT)
    output, _ = first.communicate(timeout=120)
    assert first.returncode == 130, output
    assert f"interrupted: {note} (next time, their runs go on from their last checkpoint or restart cleanly)" in output
    wait_for(lambda: not alive(zoo), "the interrupted zoo process to end", timeout=30)
    assert not (folder / DONE).exists()
    assert not list(folder.parent.parent.parent.rglob(DONE))
    second = finished_driver(args, tmp_path)
    assert second.returncode == 0, second.stdout + second.stderr
    assert "1 runs, 0 finished before (skipped), 1 to run" in second.stdout
    assert "runs 1/1 done (0 running, 0 failed)" in second.stdout
    return second.stdout


def cli_run(*seeds: int) -> list[str]:
    """:data:`CLI_RUN` with these seeds."""
    args = list(CLI_RUN)
    at = args.index("--seeds")
    return [*args[: at + 1], *(str(seed) for seed in seeds), *args[at + 2 :]]


def most_at_once(spans: list[tuple[float, float]]) -> int:
    """The most intervals that overlap at one instant (an end and a start at the same instant do not overlap)."""
    events = sorted([(end, -1) for _, end in spans] + [(start, 1) for start, _ in spans])
    busiest = running = 0
    for _, change in events:
        running += change
        busiest = max(busiest, running)
    return busiest


def training_spans(log_dir: Path) -> list[tuple[float, float]]:
    """When each run under ``log_dir`` trained, from its own Monitor file: its ``t_start``, then the end of its last
    episode."""
    spans = []
    for monitor in sorted(log_dir.rglob("0.monitor.csv")):
        lines = monitor.read_text().splitlines()
        start = json.loads(lines[0][1:])["t_start"]
        spans.append((start, start + float(lines[-1].split(",")[2])))
    return spans


class ZooCounter:
    """The most zoo runs whose working directory is under ``under`` alive at once (:func:`zoo_processes`), sampled in a
    thread."""

    def __init__(self, under: Path):
        self.under, self.most, self.done = under, 0, threading.Event()
        self.thread = threading.Thread(target=self.count, daemon=True)
        self.thread.start()

    def count(self) -> None:
        while not self.done.is_set():
            self.most = max(self.most, len(zoo_processes(self.under, include_broken=True)))
            time.sleep(0.05)

    def stop(self) -> int:
        self.done.set()
        self.thread.join(timeout=10)
        return self.most


def process_table() -> dict[int, tuple[list[str], int]]:
    """pid -> (arguments, parent pid) of every live process."""
    table = {}
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            arguments = (entry / "cmdline").read_bytes().decode(errors="replace").split("\0")
            state, parent = (entry / "stat").read_text().rsplit(")", 1)[1].split()[:2]
        except OSError:
            continue
        if state != "Z":
            table[int(entry.name)] = (arguments, int(parent))
    return table


def descendants(roots: set[int], table: dict[int, tuple[list[str], int]]) -> set[int]:
    """``roots`` and every process under them."""
    found, grew = set(roots), True
    while grew:
        more = {pid for pid, (_, parent) in table.items() if parent in found} - found
        found |= more
        grew = bool(more)
    return found


@contextlib.contextmanager
def held(pids: Iterable[int]) -> Iterator[list[int]]:
    """The processes stopped (SIGSTOP) for the block, and continued (SIGCONT) when it is left, whichever way, those that
    are still there. One that has gone before it could be stopped is an error: the block would not hold it."""
    stopped: list[int] = []
    try:
        for pid in pids:
            os.kill(pid, signal.SIGSTOP)
            stopped.append(pid)
        yield stopped
    finally:
        for pid in stopped:
            with contextlib.suppress(ProcessLookupError):
                os.kill(pid, signal.SIGCONT)


def kill_all(pids: set[int]) -> None:
    for pid in pids:
        try:
            os.kill(pid, signal.SIGKILL)
        except ProcessLookupError:
            pass


def free_ports(count: int) -> list[int]:
    sockets = [socket.socket() for _ in range(count)]
    try:
        for sock in sockets:
            sock.bind(("127.0.0.1", 0))
        return [sock.getsockname()[1] for sock in sockets]
    finally:
        for sock in sockets:
            sock.close()


def cluster_env(home: Path, **extra: str) -> dict[str, str]:
    """The environment of a node or a driver of a ``ray start`` cluster: no token but the one given (``home`` stands for
    the machine's home directory), and multi-node Ray allowed (the module forbids it for its local instance)."""
    env = {key: value for key, value in ENV.items() if not key.startswith(("RAY_AUTH_", "RAY_ENABLE_WINDOWS_OR_OSX"))}
    home.mkdir(parents=True, exist_ok=True)
    return {**env, "HOME": str(home), **extra}


class RayNodes:
    """
    A Ray cluster of ``ray start`` nodes on this machine, one CPU each, in a short temporary directory of its own (Ray's
    socket paths have a length limit). :meth:`stop` kills every process of its nodes and nothing else: no ``ray stop``,
    which would end every Ray instance on the machine, this module's own included.
    """

    def __init__(self, env: dict[str, str]):
        self.env = env  # the nodes' (and their drivers') environment unless a start is given another
        self.temp = tempfile.mkdtemp(prefix="ray", dir="/tmp")
        self.port = 0
        self.raylets: list[int] = []

    @property
    def address(self) -> str:
        return f"127.0.0.1:{self.port}"

    def start(self, command: list[str], env: dict[str, str] | None = None) -> subprocess.CompletedProcess:
        """Run a ``ray start`` command with the options that let several nodes share this machine; the raylet it started
        is appended to :attr:`raylets` on success."""
        head = "--head" in command
        agent, client = free_ports(2)
        command = [*command, "--num-cpus", "1", "--temp-dir", self.temp, "--disable-usage-stats"]
        command += ["--dashboard-agent-listen-port", str(agent)]
        if head:
            command += ["--include-dashboard", "false", "--ray-client-server-port", str(client)]
        before = set(self.find_raylets())
        result = subprocess.run(command, env=env or self.env, capture_output=True, text=True, timeout=240)
        if result.returncode == 0:
            (raylet,) = wait_for(lambda: set(self.find_raylets()) - before, "the new raylet", timeout=60)
            self.raylets.append(raylet)
        return result

    def head(self) -> None:
        self.port = free_ports(1)[0]
        result = self.start(["ray", "start", "--head", "--port", str(self.port)])
        assert result.returncode == 0, result.stdout + result.stderr

    def worker(self) -> None:
        result = self.start(["ray", "start", "--address", self.address])
        assert result.returncode == 0, result.stdout + result.stderr

    def processes(self) -> set[int]:
        """Every process of these nodes: those naming their directory or their GCS port, and everything under them (this
        test's own process and its parents excepted)."""
        table = process_table()
        mine, pid = set(), os.getpid()
        while pid > 1 and pid in table:
            mine.add(pid)
            pid = table[pid][1]

        def ours(argument: str) -> bool:
            if self.temp in argument:
                return True
            return argument.startswith(("--address=", "--gcs-address=", "--gcs_address=")) and argument.endswith(
                f":{self.port}"
            )

        roots = {pid for pid, (arguments, _) in table.items() if pid not in mine and any(map(ours, arguments))}
        return descendants(roots, table) - mine

    def find_raylets(self) -> list[int]:
        table = process_table()
        return [pid for pid in self.processes() if pid in table and table[pid][0][0].endswith("/raylet")]

    def kill_node(self, raylet: int) -> None:
        """Kill a node: its raylet and every process under it (its workers, their zoo runs, its agents)."""
        kill_all(descendants({raylet}, process_table()))

    def stop(self) -> None:
        deadline = time.time() + 30
        while (left := self.processes()) and time.time() < deadline:
            kill_all(left)
            time.sleep(0.5)
        shutil.rmtree(self.temp, ignore_errors=True)
        assert not left, left


def make_token(path: Path) -> Path:
    """A token file as ``ray get-auth-token --generate`` writes it: 64 hexadecimal digits, readable by its owner only."""
    path.write_text(secrets.token_hex(32))
    path.chmod(0o600)
    return path


def ray_driver(args: list[str], env: dict[str, str], cwd: Path, timeout: float = 900) -> subprocess.CompletedProcess:
    command = [sys.executable, "-m", "sb3_t4.experiments", *args]
    return subprocess.run(command, cwd=cwd, env=env, capture_output=True, text=True, timeout=timeout)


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


@pytest.fixture
def cluster(tmp_path: Path) -> RayNodes:
    """Two ``ray start`` nodes of one CPU each on this machine, sharing the token file ``tmp_path/auth_token`` (the
    nodes' and the drivers' environment: :attr:`RayNodes.env`)."""
    token = make_token(tmp_path / "auth_token")
    nodes = RayNodes(cluster_env(tmp_path / "home", RAY_AUTH_TOKEN_PATH=str(token)))
    try:
        nodes.head()
        nodes.worker()
        yield nodes
    finally:
        nodes.stop()


# ---------------------------------------------------------------------------------- Ray


def test_ray_runs_like_local_retries_a_lost_worker_and_reports_a_failure(tmp_path, local_runs, ray_address):
    scratch = tmp_path / "scratch"
    backend = RayBackend(address=ray_address, cpus_per_run=1, retries=2, scratch_dir=str(scratch), report_interval=1.0)
    log_dir = tmp_path / "ray"
    counter = ZooCounter(scratch)
    thread, stream, out = in_thread(TINY, log_dir, backend)
    zoo, worker = wait_for(lambda: started(scratch, "sac_t4"), "sac_t4 to run on a Ray worker")
    # held until the driver has seen this first attempt (through a progress actor that may come up late on a loaded
    # machine): an attempt the driver never saw cannot be told apart from the retry
    with held([zoo]):
        key = run_key(spec_of(TINY, "sac_t4"))
        wait_for(lambda: key in backend.attempts, "the first attempt seen by the driver", driver=(thread, stream, out))
    os.kill(worker, signal.SIGKILL)  # the Ray worker process dies mid-run
    wait_for(lambda: not alive(zoo), "its zoo process to die with it", timeout=30)
    result = finish(thread, out, stream)
    output = stream.getvalue()
    assert counter.stop() == 2  # three runs on two CPUs: never more zoo processes at once than CPUs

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
    result = finished_driver(args, tmp_path)
    assert result.returncode == 0, result.stdout + result.stderr
    assert "connected to a local Ray instance: 1 node(s), 1 CPU(s)" in result.stdout
    spec = cli_spec()
    assert_same_run(spec.folder(tmp_path / "logs"), spec_of(TINY, "sac").folder(local_runs), spec)


@pytest.mark.slow
def test_one_driver_per_log_dir_on_ray_and_a_killed_driver_leaves_it_to_the_next(tmp_path, ray_address):
    """
    Drivers on one shared log dir with the Ray backend: a second driver meets the first's lock and stops with one line
    (exit status 2) while the first finishes (exit status 0); a driver killed with SIGKILL mid-run takes its run with it
    (Ray ends the tasks of a driver that died, and the zoo dies with its task) and the next driver takes its lock over
    and finishes the run from scratch.
    """
    log_dir = tmp_path / "logs"
    args = [*CLI_RUN, "--log-dir", str(log_dir), "--backend", "ray", "--address", ray_address, "--shared-log-dir"]
    folder = cli_spec().folder(log_dir)
    first = driver(*args, cwd=tmp_path)
    try:
        zoo, _ = wait_for(lambda: started(folder, "sac"), "the first driver's run to train on a Ray worker")
        with held([zoo]):  # the first cannot end while the second starts
            second = ray_driver(args, ENV, tmp_path, timeout=180)
        error = second.stderr.strip()
        assert second.returncode == 2, second.stdout + second.stderr
        assert len(error.splitlines()) == 1 and "Traceback" not in error, error
        assert f"{log_dir / 'quick'} is in use by another driver (host " in error and f"pid {first.pid}, since" in error
        assert second.stdout == ""
        output, _ = first.communicate(timeout=300)
    finally:
        if first.poll() is None:
            first.kill()
            first.wait()
    assert first.returncode == 0, output
    assert "runs 1/1 done (0 running, 0 failed)" in output and (folder / DONE).is_file()

    shutil.rmtree(log_dir)
    killed = driver(*args, cwd=tmp_path)
    try:
        zoo, _ = wait_for(lambda: started(folder, "sac"), "the killed driver's run to train on a Ray worker")
    finally:
        killed.kill()
        killed.communicate(timeout=30)
    wait_for(lambda: not alive(zoo), "the killed driver's zoo process to end with its task", timeout=60)
    assert not (folder / DONE).exists()
    after = ray_driver(args, ENV, tmp_path, timeout=300)
    assert after.returncode == 0, after.stdout + after.stderr
    assert "took over the lock of a driver that is gone (host " in after.stdout
    assert f"pid {killed.pid}, since" in after.stdout and "runs 1/1 done (0 running, 0 failed)" in after.stdout
    assert (folder / DONE).is_file() and (folder / "train.log").read_text().count("$ ") == 1


def progress_actors() -> set[int]:
    """The processes of this test process's progress actors (under its local Ray instance)."""
    table = process_table()
    return {pid for pid in descendants({os.getpid()}, table) if table[pid][0][0].startswith("ray::_Progress")}


def test_progress_actor_lost_mid_grid_changes_only_the_progress_lines(tmp_path, ray_address):
    """The progress actor killed (Ray restarts it), then killed for good (the driver makes a new one) while the runs go
    on: the runs, their folders and their outcomes are those of the local backend (run meanwhile); no retry, no
    failure. The zoo processes are held (SIGSTOP) from the moment they train until the actor has been lost and remade,
    so that the runs span both losses however fast the machine trains and however late the actor comes up."""
    scratch, log_dir, reference = tmp_path / "scratch", tmp_path / "ray", tmp_path / "local"
    local = threading.Thread(target=run_preset, args=(LONG, reference), kwargs={"n_jobs": 2, "stream": io.StringIO()})
    local.start()
    backend = RayBackend(address=ray_address, cpus_per_run=1, retries=0, scratch_dir=str(scratch), report_interval=0.5)
    thread, stream, out = in_thread(LONG, log_dir, backend)

    driver = (thread, stream, out)
    keys = [run_key(spec) for spec in plan(LONG)]

    wait_for(lambda: started(scratch, "sac") or started(scratch, "sac_t4"), "run training on a Ray worker", driver=driver)
    zoo = [pid for pid, _ in zoo_processes(scratch)]
    assert zoo, "no zoo process to hold"
    with held(zoo):
        # the tasks go on reporting while their zoo processes are held: a report reaches the driver through the actor
        # (on a loaded machine the actor can come up after the runs have started)
        wait_for(lambda: any(key in backend.steps for key in keys), "report through the progress actor", driver=driver)
        (first,) = progress_actors()
        os.kill(first, signal.SIGKILL)
        (second,) = wait_for(lambda: progress_actors() - {first}, "restart of the progress actor by Ray", driver=driver)
        ray.kill(ray.get_actor(backend.progress_name), no_restart=True)
        recreated = wait_for(
            lambda: progress_actors() - {first, second}, "progress actor recreated by the driver", driver=driver
        )
        assert len(recreated) == 1
        assert all(alive(pid) for pid in zoo), "a held run ended while the progress actor was lost"
    result = finish(thread, out, stream)
    local.join(timeout=300)
    output = stream.getvalue()

    assert sorted(result["finished"]) == sorted(str(spec.folder(log_dir)) for spec in plan(LONG)) and not result["failed"]
    for spec in plan(LONG):
        assert_same_run(spec.folder(log_dir), spec.folder(reference), spec)
        assert (spec.folder(log_dir) / "train.log").read_text().count("$ ") == 1
    assert "worker was lost" not in output and "FAILED" not in output
    assert f"runs 2/2 done (0 running, 0 failed), steps {2 * 3000}/{2 * 3000}" in output
    wait_for(lambda: not progress_actors(), "the progress actor to end with the grid", timeout=30)


def test_driver_without_the_cluster_token_stops_with_one_line(tmp_path):
    """A head node with token authentication; drivers with no token or a wrong one: one line on stderr, exit status 2,
    nothing written."""
    token = make_token(tmp_path / "auth_token")
    nodes = RayNodes(cluster_env(tmp_path / "head", RAY_AUTH_TOKEN_PATH=str(token)))
    try:
        nodes.head()
        args = [*CLI_RUN, "--log-dir", str(tmp_path / "logs"), "--backend", "ray", "--address", nodes.address]
        for env in (cluster_env(tmp_path / "driver"), cluster_env(tmp_path / "driver", RAY_AUTH_TOKEN=secrets.token_hex(32))):
            result = ray_driver(args, env, tmp_path, timeout=180)
            error = result.stderr.strip()
            assert result.returncode == 2, result.stdout + result.stderr
            assert len(error.splitlines()) == 1 and "Traceback" not in error, error
            assert f"error: cannot authenticate to the Ray cluster at {nodes.address}: " in error
            assert "~/.ray/auth_token" in error and "RAY_AUTH_TOKEN_PATH" in error and "RAY_AUTH_MODE=disabled" in error
            assert not (tmp_path / "logs").exists()
    finally:
        nodes.stop()


@pytest.mark.slow
def test_two_nodes_of_one_cpu_never_train_more_than_two_runs_at_once(tmp_path, cluster):
    """Four runs on two nodes of one CPU: by the runs' own Monitor times, two train at once and never more."""
    log_dir = tmp_path / "logs"
    args = [*cli_run(0, 1, 2, 3), "--log-dir", str(log_dir), "--backend", "ray", "--address", cluster.address]
    result = ray_driver(args, cluster.env, tmp_path)
    assert result.returncode == 0, result.stdout + result.stderr
    assert f"connected to the Ray cluster at {cluster.address}: 2 node(s), 2 CPU(s)" in result.stdout
    assert "runs 4/4 done (0 running, 0 failed)" in result.stdout
    spans = training_spans(log_dir)
    assert len(spans) == 4 and len(list(log_dir.rglob(DONE))) == 4
    assert most_at_once(spans) == 2, spans  # both nodes trained, never more than one run each


@pytest.mark.slow
def test_losing_the_worker_node_costs_its_run_a_retry_only(tmp_path, cluster):
    """The worker node killed (its raylet and everything under it) while a run trains there: Ray runs it again on the
    head node, and the driver ends with every run finished and exit status 0."""
    scratch, log_dir = tmp_path / "scratch", tmp_path / "logs"
    args = [*cli_run(0, 1), "--log-dir", str(log_dir), "--backend", "ray", "--address", cluster.address]
    first = subprocess.Popen(
        [sys.executable, "-m", "sb3_t4.experiments", *args, "--scratch-dir", str(scratch)],
        cwd=tmp_path,
        env=cluster.env,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    try:
        worker = cluster.raylets[1]

        def on_worker() -> int | None:
            """A zoo process under the worker node's raylet, once its run is under way."""
            under = descendants({worker}, process_table())
            for pid, _ in zoo_processes(scratch, "sac"):
                try:
                    if pid in under and list(Path(os.readlink(f"/proc/{pid}/cwd")).glob("zoo/sac/*_1/0.monitor.csv")):
                        return pid
                except OSError:
                    continue
            return None

        zoo = wait_for(on_worker, "a run to train on the worker node", timeout=300)
        cluster.kill_node(worker)
        wait_for(lambda: not alive(zoo), "its zoo process to die with its node", timeout=30)
        output, _ = first.communicate(timeout=900)
    finally:
        if first.poll() is None:
            first.kill()
    assert first.returncode == 0, output
    assert re.search(r"sac Pendulum-v1 seed \d: its worker was lost, restarted from scratch on .+ \(attempt 2 of 3\)", output)
    assert "runs 2/2 done (0 running, 0 failed)" in output
    for seed in (0, 1):
        folder = next(log_dir.glob(f"quick/sac/Pendulum-v1/seed_{seed}"))
        assert (folder / DONE).is_file() and (folder / "train.log").read_text().count("$ ") == 1


def cluster_page_ray_commands() -> list[str]:
    """The commands of the Ray block of the cluster page, docs/guide/cluster.rst (comments and the pip line left out)."""
    text = (Path(__file__).resolve().parents[1] / "docs" / "guide" / "cluster.rst").read_text()
    section = text.split("\nRay\n---\n", 1)[1]
    block = section.split(".. code-block:: bash\n\n", 1)[1]
    lines = []
    for line in block.splitlines():
        if line and not line.startswith("   "):
            break  # the end of the indented block
        lines.append(line[3:])
    return [line.split("#", 1)[0].strip() for line in lines if line.startswith(("ray ", "python -m "))]


@pytest.mark.slow
def test_readme_cluster_commands_make_a_cluster_the_driver_joins(tmp_path):
    """
    The cluster page's commands, each machine (head, worker, driver) a home directory of its own: the token made on the head
    node, a worker node refused without it, then a copy of it on the worker and the driver's machine. As written but for
    HEAD_HOST (127.0.0.1), the port (a free one), the options that let two nodes share this machine (one CPU each, their
    own temporary directory, no dashboard), and a one-run preset instead of paper.
    """
    generate, head, worker, run = cluster_page_ray_commands()
    assert generate == "ray get-auth-token --generate", generate
    homes = {name: tmp_path / name for name in ("head", "worker", "driver")}
    envs = {name: cluster_env(home) for name, home in homes.items()}
    nodes = RayNodes(envs["head"])
    nodes.port = free_ports(1)[0]

    def as_here(command: str) -> list[str]:
        return shlex.split(command.replace("HEAD_HOST", "127.0.0.1").replace("6379", str(nodes.port)))

    try:
        made = subprocess.run(shlex.split(generate), env=envs["head"], capture_output=True, text=True, timeout=120)
        assert made.returncode == 0, made.stderr
        token = homes["head"] / ".ray" / "auth_token"
        assert token.read_text().strip() == made.stdout.strip() and len(made.stdout.strip()) == 64
        assert nodes.start(as_here(head)).returncode == 0
        refused = nodes.start(as_here(worker), envs["worker"])
        assert refused.returncode != 0 and "token" in (refused.stdout + refused.stderr).lower()
        for name in ("worker", "driver"):  # scp -p
            (homes[name] / ".ray").mkdir(mode=0o700)
            shutil.copy2(token, homes[name] / ".ray" / "auth_token")
        joined = nodes.start(as_here(worker), envs["worker"])
        assert joined.returncode == 0, joined.stdout + joined.stderr
        words = as_here(run)
        backend = words[words.index("--backend") : words.index("--log-dir")]
        assert backend == ["--backend", "ray", "--address", nodes.address], backend
        result = ray_driver([*CLI_RUN, *backend, "--log-dir", str(tmp_path / "logs")], envs["driver"], tmp_path)
        assert result.returncode == 0, result.stdout + result.stderr
        assert f"connected to the Ray cluster at {nodes.address}: 2 node(s), 2 CPU(s)" in result.stdout
        assert "runs 1/1 done (0 running, 0 failed)" in result.stdout
    finally:
        nodes.stop()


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
    result = finished_driver(args, tmp_path)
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


def test_two_tune_drivers_on_one_study_keep_their_own_worker_folders(tmp_path):
    """
    Two ``tune`` drivers on one study at once (as when a search is spread over two machines): they share the study, so
    both trials land in it, and each worker writes a folder of its own; a folder of the first driver is never reused.
    """
    args = ["tune", "--algo", "sac_t4", "--env", "Pendulum-v1", "--n-trials", "1", "--steps", "200"]
    args += ["--eval-episodes", "1", "--params", "learning_starts:150", "--log-dir", "tune", "--progress-interval", "5"]
    study_dir = tmp_path / "tune" / "sac_t4-Pendulum-v1"
    first = driver(*args, "--seed", "1", cwd=tmp_path)
    try:
        wait_for(lambda: (study_dir / "worker_0" / "train.log").is_file(), "the first driver's worker", timeout=120)
        second = driver(*args, "--seed", "5", cwd=tmp_path)
        outputs = [process.communicate(timeout=300)[0] for process in (first, second)]
    finally:
        for process in (first, *([second] if "second" in locals() else [])):
            if process.poll() is None:
                process.kill()
                process.wait()
    assert first.returncode == 0 and second.returncode == 0, outputs
    assert sorted(path.name for path in study_dir.iterdir() if path.is_dir()) == ["worker_0", "worker_1"]
    for worker, seed in (("worker_0", 1), ("worker_1", 5)):
        log = (study_dir / worker / "train.log").read_text()
        assert log.count("$ ") == 1 and f"--seed {seed} " in log.splitlines()[0], log[:500]
        assert len(list((study_dir / worker / "sac_t4").glob("report_Pendulum-v1_*.csv"))) == 1
    from optuna.storages.journal import JournalFileBackend

    study = optuna.load_study(
        study_name="sac_t4-Pendulum-v1",
        storage=optuna.storages.JournalStorage(JournalFileBackend(str(study_dir / "study.log"))),
    )
    assert sum(trial.state == optuna.trial.TrialState.COMPLETE for trial in study.trials) == 2


def test_worker_folders_claimed_at_once_are_distinct_and_never_an_earlier_one(tmp_path):
    from sb3_t4.experiments.tune import claim_worker_folders

    (tmp_path / "worker_1").mkdir(parents=True)
    (tmp_path / "worker_1" / "train.log").write_text("an earlier driver's worker")
    claims: list[list[Path]] = []
    barrier = threading.Barrier(4)

    def claim() -> None:
        barrier.wait()
        claims.append(claim_worker_folders(tmp_path, 3))

    threads = [threading.Thread(target=claim) for _ in range(4)]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join(timeout=30)
    folders = [folder for claimed in claims for folder in claimed]
    assert len(claims) == 4 and len(folders) == len(set(folders)) == 12
    assert tmp_path / "worker_1" not in folders and (tmp_path / "worker_1" / "train.log").read_text().startswith("an earlier")
    assert sorted(int(folder.name.split("_")[1]) for folder in folders) == [0, *range(2, 13)]


def test_tune_driver_outlives_a_study_storage_that_does_not_answer_for_a_while(tmp_path, capsys, monkeypatch):
    """The driver's reads of the study (its progress lines) fail for a while, as with a database restarting: those lines
    lose their counts, the worker goes on, and the tuning ends as usual."""
    real, failed = optuna.study.Study.get_trials, []
    worker_log = tmp_path / "tune" / "sac_t4-Pendulum-v1" / "worker_0" / "train.log"

    def flaky(self, *args, **kwargs):  # the driver's own reads only: the worker is another process
        if worker_log.exists() and len(failed) < 4:  # the first four once the worker has started: two progress lines
            failed.append(None)
            raise OSError("the storage is away")
        return real(self, *args, **kwargs)

    monkeypatch.setattr(optuna.study.Study, "get_trials", flaky)
    monkeypatch.chdir(tmp_path)
    args = ["tune", "--algo", "sac_t4", "--env", "Pendulum-v1", "--n-trials", "1", "--steps", "200", "--eval-episodes", "1"]
    args += ["--params", "learning_starts:150", "--log-dir", "tune", "--progress-interval", "0.5"]
    assert main(args) == 0
    output = capsys.readouterr().out
    # each line first checks the running trials for dead workers, then counts: both reads fail, neither stops the driver
    assert output.count("trials: unknown now (OSError reading the study)") == 2, output
    assert output.count("could not check the running trials now (OSError: the storage is away)") == 2, output
    assert "workers 1/1 done, trials: 1 complete" in output and "best trial 1: value" in output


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
    result = finished_driver(args, tmp_path)
    assert result.returncode == 0, result.stdout + result.stderr
    assert "workers 2/2 done, trials: 2 complete" in result.stdout and "--trial-id" in result.stdout


def state_of(pid: int) -> str:
    return (Path("/proc") / str(pid) / "stat").read_text().rsplit(")", 1)[1].split()[0]


def test_held_processes_are_continued_however_the_block_ends():
    """The helper the Ray tests pause zoo processes with: stopped inside, running again after, even when the block
    fails or one of them has ended meanwhile."""
    sleepers = [subprocess.Popen(["sleep", "60"]) for _ in range(2)]
    try:
        with pytest.raises(RuntimeError, match="inside"), held(p.pid for p in sleepers) as stopped:
            assert stopped == [p.pid for p in sleepers]
            assert wait_for(lambda: all(state_of(p.pid) == "T" for p in sleepers), "both to stop", timeout=10)
            sleepers[1].kill()
            sleepers[1].wait()  # gone before the block ends: continuing it must not fail
            raise RuntimeError("inside")
        assert wait_for(lambda: state_of(sleepers[0].pid) != "T", "the held one to run again", timeout=10)
        with pytest.raises(ProcessLookupError), held([sleepers[1].pid]):
            pass  # one already gone cannot be held
    finally:
        for p in sleepers:
            p.kill()
            p.wait()
