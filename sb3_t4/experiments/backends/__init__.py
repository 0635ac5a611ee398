"""
Where the runs of :func:`sb3_t4.experiments.grid.run_preset` execute: this machine's process pool (``local``, the
default), Ray tasks (``ray``) or a Slurm job array through submitit (``slurm``).

Every backend executes a run the same way (the zoo command of :meth:`~sb3_t4.experiments.runner.RunSpec.command`, one
thread, in an emptied run folder; ``done.json`` last, on success), so the run folders are the same whichever backend
wrote them:

- ``local`` (:mod:`.local`): ``--n-jobs`` subprocesses, each writing its run folder in place;
- ``ray`` (:mod:`.ray_cluster`): one Ray task per run, holding ``cpus_per_run`` CPUs from its start to its end, its
  folder sent back to the driver (or written in place on a shared log dir); a lost worker or node is retried;
- ``slurm`` (:mod:`.slurm`): one job array through submitit on the cluster's shared filesystem; a job that ends
  without a result is submitted again.

Ray and submitit are imported only when their backend is used (the ``ray`` and ``slurm`` extras); everything that can
be checked (a missing extra, an unreachable Ray address, a bad option) is an error before anything is submitted.

One module per engine, as submitit lays out its executors, beside :mod:`.core` (the interface every backend
implements); this module builds a backend by name or from the command line.
"""

from __future__ import annotations

import argparse
from typing import Any

from sb3_t4.experiments.backends.core import INSTALL, Backend, BackendError, Outcome, require, run_command, start_command
from sb3_t4.experiments.backends.local import LocalBackend
from sb3_t4.experiments.backends.ray_cluster import RAY_FLAGS, RayBackend, connect_ray
from sb3_t4.experiments.backends.slurm import SLURM_FLAGS, SlurmBackend, estimated_minutes, parse_slurm_time

__all__ = [
    "BACKENDS",
    "INSTALL",
    "RAY_FLAGS",
    "SLURM_FLAGS",
    "Backend",
    "BackendError",
    "LocalBackend",
    "Outcome",
    "RayBackend",
    "SlurmBackend",
    "add_backend_arguments",
    "backend_from_arguments",
    "check_backend_arguments",
    "connect_ray",
    "estimated_minutes",
    "make_backend",
    "parse_slurm_time",
    "require",
    "run_command",
    "start_command",
]


#: Backend name -> class.
BACKENDS: dict[str, type[Backend]] = {"local": LocalBackend, "ray": RayBackend, "slurm": SlurmBackend}


def make_backend(name: str, **options: Any) -> Backend:
    """The backend ``name`` (``local``, ``ray`` or ``slurm``) built with ``options`` (its constructor's arguments)."""
    if name not in BACKENDS:
        raise BackendError(f"unknown backend {name!r}: expected one of {sorted(BACKENDS)}")
    return BACKENDS[name](**options)


# ---------------------------------------------------------------------------------- command line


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
