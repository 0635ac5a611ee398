"""
Distributed tuning: ``--workers`` RL Zoo ``-optimize`` workers sharing one Optuna study, on this machine, on Ray or on
Slurm (the backends of :mod:`sb3_t4.experiments.backends`)::

    python -m sb3_t4.experiments tune --algo sac_t4 --env Hopper-v5 --workers 8 --n-trials 10 --steps 100000 --backend ray

The study is created once, by the driver, then every worker runs ``python -m rl_zoo3.train -optimize`` on it with its
own ``--seed`` (the zoo seeds its Optuna sampler with it; on a study that goes on, the first seeds from ``--seed`` on
that no earlier start used, :func:`worker_seeds`) in ``<log-dir>/<study>/worker_<i>/`` (``train.log``, the zoo's
report CSV). ``--n-trials`` counts per worker; ``--max-total-trials`` caps the whole study (the zoo counts running,
complete and pruned trials). Without ``--storage`` the study is an Optuna journal file,
``<log-dir>/<study>/study.log``, which needs no database; on several machines it must be on a shared filesystem (or
pass an RDB URL such as ``postgresql://...``).

``--search-space trace`` keeps every backbone hyperparameter of the YAML and tunes the trace parameters alone (for
SB3's own ``sac``, ``td3`` and ``tqc``: ``n_steps``), and enqueues the packaged configuration as the study's first
trial (:mod:`sb3_t4.zoo.samplers`). The zoo's own algorithms read the backbone's entry of sb3_t4's ``<algo>_t4.yml``
without its trace keys (written to ``<log-dir>/<study>/baseline.yml`` and passed as ``-conf``), so that a baseline
study and an operator's share every other hyperparameter.

A study that was stopped (its driver and workers killed) and is started again first marks FAIL the trials that were
RUNNING with no live worker, and enqueues their parameters again (:func:`sb3_t4.zoo.trials.fail_dead_trials`): on the
machine that ran them a dead worker is known at once, elsewhere by its heartbeat. The same check runs with every
progress line, so a second driver on the same study never fails the first one's live trials, and a dead worker on
another machine is noticed while the study goes on. ``--max-total-trials`` therefore counts finished trials (complete
and pruned) and the live running ones.

When the workers are done the driver prints the trial counts as the storage holds them, the best trial, its parameters
and the command that retrains it with the zoo's ``--trial-id``. The zoo ignores ``--trial-id 0`` (it tests the id for
truth), so a study created here starts with one placeholder trial (state FAIL, user attribute ``placeholder``) that
takes number 0: every real trial has an id the zoo accepts. For a best trial 0 of a study made elsewhere, the printed
command passes its parameters with ``-params``.
"""

from __future__ import annotations

import argparse
import os
import shlex
import signal
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from sb3_t4.experiments.backends import (
    BackendError,
    SlurmBackend,
    add_backend_arguments,
    backend_from_arguments,
    connect_ray,
    parse_slurm_time,
    run_command,
    start_command,
)
from sb3_t4.experiments.runner import baseline_config, is_zoo_baseline

__all__ = ["add_arguments", "main", "open_storage", "retrain_command", "tune", "worker_arguments"]

#: The user attribute of the placeholder trial 0.
PLACEHOLDER = "placeholder"

#: The study's user attribute listing the sampler seeds its drivers have handed out.
SEEDS_USED = "sb3_t4_seeds_used"
#: The user attribute of the enqueued trial of the packaged configuration (``--search-space trace``).
PACKAGED = "sb3_t4_packaged"


def _param(text: str) -> tuple[str, str]:
    if ":" not in text:
        raise argparse.ArgumentTypeError(f"expected KEY:VALUE (as RL Zoo's -params), got {text!r}")
    key, value = text.split(":", 1)
    return key, value


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The ``tune`` subcommand's options."""
    parser.add_argument("--algo", required=True, help="RL Zoo --algo (sac_t4, td3_pql, ...)")
    parser.add_argument("--env", required=True, help="Gymnasium id")
    parser.add_argument("--workers", type=int, default=1, help="zoo -optimize workers sharing the study")
    parser.add_argument("--n-trials", type=int, default=10, help="trials per worker (the zoo's --n-trials)")
    parser.add_argument("--steps", type=int, required=True, help="env steps per trial (the zoo's -n)")
    parser.add_argument("--max-total-trials", type=int, help="cap on the trials of the whole study")
    parser.add_argument("--storage", help="Optuna storage URL or a .log journal path (default: <log-dir>/<study>/study.log)")
    parser.add_argument("--study-name", help="default: <algo>-<env>")
    parser.add_argument("--log-dir", default="logs/tune", help="root of the study folders (default: logs/tune)")
    parser.add_argument(
        "--seed",
        type=int,
        default=1,
        help="worker i (from 0) seeds its sampler with SEED + i (default 1); on a study that goes on, the workers take "
        "the first seeds from SEED on that no earlier start used",
    )
    parser.add_argument("--sampler", default="tpe", choices=["random", "tpe"], help="the zoo's --sampler")
    parser.add_argument("--pruner", default="median", choices=["halving", "median", "none"], help="the zoo's --pruner")
    parser.add_argument("--n-startup-trials", type=int, help="the zoo's --n-startup-trials (per worker)")
    parser.add_argument("--n-evaluations", type=int, help="the zoo's --n-evaluations (per trial)")
    parser.add_argument("--eval-episodes", type=int, help="the zoo's --eval-episodes (per evaluation)")
    parser.add_argument("--params", nargs="+", type=_param, default=[], help="-params KEY:VALUE for every trial")
    parser.add_argument(
        "--search-space",
        default="full",
        choices=["full", "trace"],
        help="full: the zoo's backbone sampler plus the trace parameters; trace: the trace parameters only (SB3's "
        "n_steps for the zoo's sac, td3, tqc), the YAML's backbone kept, the packaged configuration enqueued first",
    )
    parser.add_argument("--progress-interval", type=float, default=15.0, help="seconds between progress lines")
    add_backend_arguments(parser)


def _absolute_storage(storage: str) -> str:
    """A storage every worker reads the same whatever its working directory: journal paths and SQLite files made absolute."""
    if storage.endswith(".log") and "://" not in storage:
        return str(Path(storage).expanduser().resolve())
    prefix = "sqlite:///"
    if storage.startswith(prefix) and not storage.startswith(prefix + "/"):
        return prefix + str(Path(storage[len(prefix) :]).resolve())
    return storage


def open_storage(storage: str) -> Any:
    """What Optuna takes for ``storage``: a journal file storage for a path ending in ``.log`` (as the zoo reads it), else
    the URL."""
    optuna = require_optuna()
    if storage.endswith(".log"):
        from optuna.storages.journal import JournalFileBackend

        Path(storage).parent.mkdir(parents=True, exist_ok=True)
        return optuna.storages.JournalStorage(JournalFileBackend(storage))
    return storage


def require_optuna() -> Any:
    try:
        import optuna
    except ImportError:
        raise BackendError("tune needs Optuna, which is not installed: pip install optuna (the zoo extra)") from None
    optuna.logging.set_verbosity(optuna.logging.WARNING)
    return optuna


def create_study(storage: str, study_name: str) -> Any:
    """Create the study once (or load it), with the placeholder trial 0 when it is new."""
    optuna = require_optuna()
    study = optuna.create_study(
        storage=open_storage(storage), study_name=study_name, direction="maximize", load_if_exists=True
    )
    if not study.trials:
        study.add_trial(
            optuna.trial.create_trial(
                state=optuna.trial.TrialState.FAIL,
                user_attrs={PLACEHOLDER: "takes number 0, which the zoo's --trial-id ignores"},
            )
        )
    return study


def worker_seeds(study: Any, seed: int, workers: int) -> list[int]:
    """
    The sampler seeds of this start's workers: from ``seed`` on, the first ``workers`` seeds that no earlier start of
    the study handed out, so that a resumed worker never replays the random draws of an earlier one (a TPE sampler
    seeded again draws its startup trials again), while drivers given other ``--seed`` values keep theirs. The seeds
    handed out are kept in the study (user attribute ``sb3_t4_seeds_used``); for a study started before they were
    kept, ``seed`` and the next seeds, one per trial it holds, count as used.
    """
    recorded = study.user_attrs.get(SEEDS_USED)
    if recorded is None:
        held = sum(PLACEHOLDER not in trial.user_attrs for trial in study.get_trials(deepcopy=False))
        used = set(range(seed, seed + held))
    else:
        used = {int(value) for value in recorded}
    seeds: list[int] = []
    candidate = seed
    while len(seeds) < workers:
        if candidate not in used:
            seeds.append(candidate)
        candidate += 1
    study.set_user_attr(SEEDS_USED, sorted(used | set(seeds)))
    return seeds


def worker_arguments(
    args: argparse.Namespace, storage: str, study_name: str, seed: int, conf: Path | None = None
) -> list[str]:
    """The arguments after ``python`` of one worker: the zoo's ``-optimize`` on the shared study, one thread (``-conf``
    ``conf`` when given)."""
    arguments = ["-m", "rl_zoo3.train", "--algo", args.algo, "--env", args.env, "-optimize", "-n", str(args.steps)]
    if conf is not None:
        arguments += ["-conf", str(conf)]
    arguments += ["--n-trials", str(args.n_trials), "--storage", storage, "--study-name", study_name, "--seed", str(seed)]
    arguments += ["-f", ".", "--no-optim-plots", "--num-threads", "1", "--n-jobs", "1"]
    arguments += ["--sampler", args.sampler, "--pruner", args.pruner]
    for flag, value in (
        ("--max-total-trials", args.max_total_trials),
        ("--n-startup-trials", args.n_startup_trials),
        ("--n-evaluations", args.n_evaluations),
        ("--eval-episodes", args.eval_episodes),
    ):
        if value is not None:
            arguments += [flag, str(value)]
    if args.params:
        arguments += ["-params", *(f"{key}:{value}" for key, value in args.params)]
    return arguments


def _render(value: Any) -> str:
    """A hyperparameter as the Python expression that the zoo's ``-params`` evaluates (``nn`` is torch.nn there)."""
    if isinstance(value, type):
        return f"nn.{value.__name__}" if value.__module__.startswith("torch.nn") else value.__name__
    if isinstance(value, dict):
        return "dict(" + ",".join(f"{key}={_render(item)}" for key, item in value.items()) + ")"
    if isinstance(value, list | tuple):
        items = ",".join(_render(item) for item in value)
        return f"[{items}]" if isinstance(value, list) else f"({items}{',' if len(value) == 1 else ''})"
    return repr(value)


def retrain_command(
    algo: str,
    env: str,
    storage: str,
    study_name: str,
    trial: Any,
    params: Sequence[tuple[str, str]] = (),
    conf: Path | None = None,
) -> list[str]:
    """
    The zoo command that retrains ``trial`` (its own budget from the YAML; add ``-n`` for another): ``--trial-id`` for a
    trial number the zoo accepts (1 and up), the trial's converted hyperparameters as ``-params`` for trial 0; ``-conf
    conf`` when the study's workers read one (a zoo baseline).
    """
    command = ["python", "-m", "rl_zoo3.train", "--algo", algo, "--env", env]
    if conf is not None:
        command += ["-conf", str(conf)]
    extra = [f"{key}:{value}" for key, value in params]
    if trial.number > 0:
        command += ["--storage", storage, "--study-name", study_name, "--trial-id", str(trial.number)]
    else:
        import sb3_t4.zoo

        sb3_t4.zoo.register()
        from rl_zoo3.hyperparams_opt import HYPERPARAMS_CONVERTER

        converted = HYPERPARAMS_CONVERTER[algo](dict(trial.params))
        extra = [f"{key}:{_render(value)}" for key, value in converted.items()] + extra
    if extra:
        command += ["-params", *extra]
    return command


def claim_worker_folders(log_dir: Path, count: int) -> list[Path]:
    """
    ``count`` new worker folders under the study's folder ``log_dir``: ``worker_<i>`` for the lowest ``i`` whose
    folder does not exist, each created here. Drivers on one study share the study on purpose (its storage gives each
    trial a number of its own, so that more drivers mean more workers on one search); what they must not share is a
    worker folder, whose ``train.log`` and zoo report a worker writes. ``mkdir`` fails on a folder that exists, so two
    drivers claiming at once get different folders, and a folder of an earlier driver is never reused or deleted.
    """
    log_dir.mkdir(parents=True, exist_ok=True)
    folders: list[Path] = []
    index = 0
    while len(folders) < count:
        folder = log_dir / f"worker_{index}"
        try:
            folder.mkdir()
            folders.append(folder)
        except FileExistsError:
            pass
        index += 1
    return folders


# ---------------------------------------------------------------------------------- the workers on each backend


class _LocalWorkers:
    """The workers as child processes of the driver, which die with it (a driver killed takes its workers along)."""

    def __init__(self, runs: list[tuple[list[str], Path]], extra_env: dict[str, str]):
        self.processes = [start_command(arguments, folder, extra_env) for arguments, folder in runs]

    def poll(self) -> list[int | None]:
        return [process.poll() for process in self.processes]

    def cancel(self) -> None:
        for process in self.processes:
            if process.poll() is None:
                try:
                    os.killpg(process.pid, signal.SIGKILL)
                except ProcessLookupError:
                    pass
                process.wait()

    def close(self) -> None:
        return None


class _RayWorkers:
    def __init__(
        self,
        runs: list[tuple[list[str], Path]],
        args: argparse.Namespace,
        say: Callable[[str], None],
        extra_env: dict[str, str],
    ):
        cpus = args.cpus_per_run or 1
        self.owns = connect_ray(args.address, len(runs) * cpus, say)
        import ray

        task = ray.remote(run_command).options(num_cpus=cpus, max_retries=2 if args.retries is None else args.retries)
        # ray's stubs type a remote function by its positional arity without the defaults: run_command's third
        # parameter has one, so the typed RemoteFunction takes two arguments
        self.refs = [task.remote(arguments, str(folder), extra_env) for arguments, folder in runs]  # type: ignore[call-arg]
        self.codes: dict[int, int] = {}

    def poll(self) -> list[int | None]:
        import ray

        for index, ref in enumerate(self.refs):
            if index in self.codes:
                continue
            ready, _ = ray.wait([ref], timeout=0)
            if ready:
                try:
                    self.codes[index] = ray.get(ref)
                except ray.exceptions.RayError:
                    self.codes[index] = -1
        return [self.codes.get(index) for index in range(len(self.refs))]

    def cancel(self) -> None:
        import ray

        for ref in self.refs:
            try:
                ray.cancel(ref, force=True)
            except Exception:
                pass

    def close(self) -> None:
        import ray

        if self.owns and ray.is_initialized():
            ray.shutdown()


class _SlurmWorkers:
    def __init__(
        self,
        runs: list[tuple[list[str], Path]],
        args: argparse.Namespace,
        log_dir: Path,
        name: str,
        say: Callable[[str], None],
        extra_env: dict[str, str],
    ):
        if args.slurm_time is None:
            raise BackendError("tune --backend slurm needs --slurm-time: a worker runs --n-trials trials of --steps steps")
        backend = backend_from_arguments(args, n_jobs=len(runs))
        assert isinstance(backend, SlurmBackend)
        backend.open(log_dir, {}, say)
        self.backend = backend
        backend.executor.update_parameters(**backend.parameters(name, parse_slurm_time(args.slurm_time)))
        with backend.executor.batch():
            self.jobs = [backend.executor.submit(run_command, arguments, str(folder), extra_env) for arguments, folder in runs]
        say(f"submitted {len(self.jobs)} array task(s) as job {self.jobs[0].job_id.split('_')[0]}")

    def poll(self) -> list[int | None]:
        codes: list[int | None] = []
        for job in self.jobs:
            if not job.done():
                codes.append(None)
                continue
            try:
                codes.append(int(job.result()))
            except Exception:  # ended without a result, or an error in the job
                codes.append(-1)
        return codes

    def cancel(self) -> None:
        self.backend.cancel_jobs(self.jobs)

    def close(self) -> None:
        return None


# ---------------------------------------------------------------------------------- driver


def _counts(study: Any) -> dict[str, int]:
    counts: dict[str, int] = {}
    for trial in study.get_trials(deepcopy=False):
        if PLACEHOLDER in trial.user_attrs:
            continue
        counts[trial.state.name] = counts.get(trial.state.name, 0) + 1
    return counts


def _format_counts(counts: dict[str, int]) -> str:
    names = ("COMPLETE", "PRUNED", "RUNNING", "FAIL")
    text = ", ".join(f"{counts.get(name, 0)} {name.lower()}" for name in names)
    return text + (f", {counts['WAITING']} waiting" if counts.get("WAITING") else "")


def _fail_dead_trials(study: Any, say: Callable[[str], None]) -> int:
    """Mark FAIL the running trials whose workers are dead (a line each); best effort, as the progress lines."""
    from sb3_t4.zoo.trials import fail_dead_trials

    try:
        failed = fail_dead_trials(study)
    except Exception as error:
        say(f"could not check the running trials now ({type(error).__name__}: {error})")
        return 0
    for number, reason in failed:
        say(f"trial {number} was RUNNING but {reason}: marked FAIL, its parameters enqueued again")
    return len(failed)


def enqueue_packaged(study: Any, algo: str, env: str, say: Callable[[str], None]) -> None:
    """Enqueue the packaged configuration of ``algo`` on ``env`` (trace search space) unless the study has it already."""
    from sb3_t4.zoo.samplers import packaged_trace_params

    if any(PACKAGED in trial.user_attrs for trial in study.get_trials(deepcopy=False)):
        return
    params = packaged_trace_params(algo, env)
    study.enqueue_trial(params, user_attrs={PACKAGED: True})
    say("enqueued the packaged configuration first: " + ", ".join(f"{key}={value!r}" for key, value in params.items()))


def write_baseline_config(algo: str, env: str, folder: Path) -> Path:
    """The YAML a zoo baseline's workers read (``-conf``): sb3_t4's ``<algo>_t4.yml`` entry without the trace keys."""
    import yaml

    folder.mkdir(parents=True, exist_ok=True)
    path = folder / "baseline.yml"
    content = (
        f"# {algo} on {env}: the {algo}_t4.yml entry of sb3_t4 without its trace keys, so that the baseline shares every\n"
        "# other hyperparameter with the multi-step algorithms\n" + yaml.safe_dump(baseline_config(algo, env), sort_keys=False)
    )
    if not path.is_file() or path.read_text() != content:
        path.write_text(content)
    return path


def _progress_counts(study: Any) -> str:
    """The trial counts of a progress line, best effort: a storage that does not answer now (a database restarting, a
    shared filesystem away) costs this line its counts, never the workers."""
    try:
        return _format_counts(_counts(study))
    except Exception as error:
        return f"unknown now ({type(error).__name__} reading the study)"


def tune(args: argparse.Namespace, stream: Any = None) -> int:
    """Run the ``tune`` subcommand (see the module docstring); 0 when every worker succeeded and a trial completed."""
    stream = stream or sys.stdout

    def say(text: str) -> None:
        print(f"[tune] {text}", file=stream, flush=True)

    for flag, value in (("--workers", args.workers), ("--n-trials", args.n_trials), ("--steps", args.steps)):
        if value < 1:
            raise BackendError(f"{flag} must be at least 1, got {value}")
    for flag, given in (("--shared-log-dir", args.shared_log_dir), ("--scratch-dir", args.scratch_dir)):
        if given:
            raise BackendError(f"{flag} is an option of run, not of tune (the workers write under --log-dir)")
    backend_from_arguments(args, n_jobs=args.workers)  # the option checks (Slurm's own happen again below)
    study_name = args.study_name or f"{args.algo}-{args.env}"
    log_dir = Path(args.log_dir).resolve() / study_name
    storage = _absolute_storage(args.storage or str(log_dir / "study.log"))
    search_space = getattr(args, "search_space", "full")
    extra_env = {"SB3_T4_SEARCH_SPACE": search_space}
    conf = write_baseline_config(args.algo, args.env, log_dir) if is_zoo_baseline(args.algo) else None
    study = create_study(storage, study_name)
    seeds = worker_seeds(study, args.seed, args.workers)  # before this start adds trials of its own
    _fail_dead_trials(study, say)
    if search_space == "trace":
        try:
            enqueue_packaged(study, args.algo, args.env, say)
        except ValueError as error:
            raise BackendError(str(error)) from None
    folders = claim_worker_folders(log_dir, args.workers)
    runs = [
        (worker_arguments(args, storage, study_name, seed, conf), folder) for seed, folder in zip(seeds, folders, strict=True)
    ]
    say(
        f"study {study_name} in {storage}: {_format_counts(_counts(study))} before; {args.workers} worker(s) x "
        f"{args.n_trials} trial(s) of {args.steps} steps on the {args.backend} backend, seeds {seeds[0]}..{seeds[-1]}, "
        f"{search_space} search space"
    )
    start, last = time.time(), 0.0
    if args.backend == "ray":
        workers: Any = _RayWorkers(runs, args, say, extra_env)
    elif args.backend == "slurm":
        workers = _SlurmWorkers(runs, args, log_dir, f"sb3_t4_tune_{study_name}", say, extra_env)
    else:
        workers = _LocalWorkers(runs, extra_env)
    try:
        while True:
            codes = workers.poll()
            now = time.time()
            finished = all(code is not None for code in codes)
            if finished or now - last >= args.progress_interval:
                last = now
                _fail_dead_trials(study, say)
                running = sum(code is None for code in codes)
                say(
                    f"workers {len(codes) - running}/{len(codes)} done, trials: {_progress_counts(study)}, "
                    f"elapsed {time.strftime('%H:%M:%S', time.gmtime(now - start))}"
                )
            if finished:
                break
            time.sleep(1.0)
    except KeyboardInterrupt:
        say("interrupted: stopping the workers (the study keeps the trials that ended)")
        workers.cancel()
        raise
    finally:
        workers.close()
    failed = [index for index, code in enumerate(codes) if code != 0]
    for index in failed:
        say(f"worker {index} FAILED (exit {codes[index]}, see {runs[index][1] / 'train.log'})")
    study = require_optuna().load_study(storage=open_storage(storage), study_name=study_name)
    _fail_dead_trials(study, say)  # a worker that ended without finishing its trial (killed by its engine)
    say(f"study {study_name} now: {_format_counts(_counts(study))}")
    try:
        best = study.best_trial
    except ValueError:
        say("no trial completed")
        return 1
    say(f"best trial {best.number}: value {best.value}")
    for key, value in best.params.items():
        say(f"    {key}: {value}")
    command = retrain_command(args.algo, args.env, storage, study_name, best, list(args.params), conf)
    say("retrain it: " + " ".join(shlex.quote(part) for part in command))
    return 1 if failed else 0


def main(args: argparse.Namespace) -> int:
    """The ``tune`` subcommand, with its errors as one line and an interruption as exit status 130."""
    try:
        return tune(args)
    except BackendError as error:
        print(f"python -m sb3_t4.experiments tune: error: {error}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130
