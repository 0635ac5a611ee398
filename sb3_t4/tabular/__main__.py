"""
Command line of the tabular lab.

.. code-block:: bash

    python -m sb3_t4.tabular --env CliffWalking-v1 --out reports/tabular
    python -m sb3_t4.tabular --env CliffWalking-v1 FrozenLake-v1 random --out benchmarks/tabular

Writes PNG figures, CSVs and ``summary.md`` into ``--out``.
"""

from __future__ import annotations

import argparse
import ctypes
import math
import shlex
import sys
import time
from pathlib import Path

import numpy as np
import torch as th

from sb3_t4.tabular.experiments import (
    LabConfig,
    build_env,
    diagnostics_results,
    evaluation_frame,
    lemma2_results,
    meeting_results,
    operators_frame,
)
from sb3_t4.tabular.report import (
    write_diagnostics,
    write_evaluation,
    write_lemma2,
    write_meeting,
    write_operators,
    write_summary,
)

SECTIONS = ("diagnostics", "lemma2", "meeting", "operators", "evaluation")


def limit_blas_threads(threads: int) -> str:
    """
    Set the thread count of the OpenBLAS library numpy loaded (small matrices on shared cores run far
    faster single-threaded). Uses ``threadpoolctl`` when installed, else the library's own setter.

    :return: a description of what was done
    """
    try:
        from threadpoolctl import threadpool_limits

        threadpool_limits(threads)
        return f"{threads} (threadpoolctl)"
    except ImportError:
        pass
    names = (
        "openblas_set_num_threads",
        "openblas_set_num_threads64_",
        "scipy_openblas_set_num_threads64_",
        "scipy_openblas_set_num_threads",
    )
    try:
        with open("/proc/self/maps") as handle:
            paths = {line.split()[-1] for line in handle if "openblas" in line.lower() and line.split()[-1].startswith("/")}
    except OSError:
        paths = set()
    for path in sorted(paths):
        try:
            library = ctypes.CDLL(path)
        except OSError:
            continue
        for name in names:
            setter = getattr(library, name, None)
            if setter is not None:
                setter(ctypes.c_int(threads))
                return f"{threads} (OpenBLAS)"
    return "library default (could not set)"


def _cap(text: str) -> float:
    return math.inf if text in ("inf", "infinity") else int(text)


def _pair(text: str) -> tuple[str, str]:
    behaviour, sep, target = text.partition(",")
    if not sep:
        raise argparse.ArgumentTypeError(f"a pair is 'behaviour,target', got {text!r}")
    return behaviour, target


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    """Parse the command line."""
    defaults = LabConfig()
    parser = argparse.ArgumentParser(prog="python -m sb3_t4.tabular", description=__doc__.split("\n\n")[0].strip())
    parser.add_argument(
        "--env", nargs="+", default=defaults.envs, help="toy-text env ids and/or 'random' (default: %(default)s)"
    )
    parser.add_argument("--out", type=Path, default=defaults.out, help="output folder (default: %(default)s)")
    parser.add_argument("--seed", type=int, default=defaults.seed, help="master seed (default: %(default)s)")
    parser.add_argument("--gamma", type=float, default=defaults.gamma, help="discount (default: %(default)s)")
    parser.add_argument(
        "--lambda", dest="lambda_", type=float, default=defaults.lambda_, help="trace decay (default: %(default)s)"
    )
    parser.add_argument(
        "--behaviour", default=defaults.behaviour, help="uniform | optimal | eps:<e> | softmax:<T> (default: %(default)s)"
    )
    parser.add_argument("--target", default=defaults.target, help="policy spec as --behaviour (default: %(default)s)")
    parser.add_argument(
        "--pairs", nargs="+", type=_pair, default=None, help="behaviour,target pairs of the meeting and operator grids"
    )
    parser.add_argument(
        "--caps", nargs="+", type=int, default=defaults.caps, help="caps of the evaluation (default: %(default)s)"
    )
    parser.add_argument(
        "--grid-gammas", nargs="+", type=float, default=defaults.grid_gammas, help="discounts of the Theorem 1 grid"
    )
    parser.add_argument(
        "--grid-lambdas", nargs="+", type=float, default=defaults.grid_lambdas, help="trace decays of the grid"
    )
    parser.add_argument(
        "--grid-caps", nargs="+", type=_cap, default=defaults.grid_caps, help="caps of the grid ('inf' allowed)"
    )
    parser.add_argument("--seeds", type=int, default=defaults.seeds, help="evaluation runs (default: %(default)s)")
    parser.add_argument("--iterations", type=int, default=defaults.iterations, help="evaluation sweeps (default: %(default)s)")
    parser.add_argument(
        "--segments", type=int, default=defaults.segments, help="segments per pair and sweep (default: %(default)s)"
    )
    parser.add_argument("--step-size", type=float, default=defaults.step_size, help="evaluation step (default: %(default)s)")
    parser.add_argument(
        "--meeting-samples", type=int, default=defaults.meeting_samples, help="simulated chains (default: %(default)s)"
    )
    parser.add_argument(
        "--n-states", type=int, default=defaults.n_states, help="states of the random MDP (default: %(default)s)"
    )
    parser.add_argument(
        "--n-actions", type=int, default=defaults.n_actions, help="actions of the random MDP (default: %(default)s)"
    )
    parser.add_argument("--branching", type=int, default=None, help="next-state support of the random MDP (default: dense)")
    parser.add_argument(
        "--sections", nargs="+", choices=SECTIONS, default=list(SECTIONS), help="sections to run (default: all)"
    )
    parser.add_argument("--threads", type=int, default=1, help="BLAS and torch threads (default: %(default)s)")
    args = parser.parse_args(argv)
    if not 0.0 <= args.gamma < 1.0:
        parser.error(f"--gamma must be in [0, 1), got {args.gamma}")
    if not 0.0 <= args.lambda_ <= 1.0:
        parser.error(f"--lambda must be in [0, 1], got {args.lambda_}")
    if min(args.caps) < 1 or sorted(args.caps) != args.caps:
        parser.error("--caps must be increasing integers >= 1")
    return args


def main(argv: list[str] | None = None) -> int:
    """Run the lab; returns the exit status."""
    argv = list(sys.argv[1:] if argv is None else argv)
    args = parse_args(argv)
    blas = limit_blas_threads(args.threads)
    th.set_num_threads(args.threads)
    config = LabConfig(
        envs=args.env,
        out=args.out,
        seed=args.seed,
        gamma=args.gamma,
        lambda_=args.lambda_,
        behaviour=args.behaviour,
        target=args.target,
        caps=args.caps,
        grid_gammas=args.grid_gammas,
        grid_lambdas=args.grid_lambdas,
        grid_caps=args.grid_caps,
        seeds=args.seeds,
        iterations=args.iterations,
        segments=args.segments,
        step_size=args.step_size,
        meeting_samples=args.meeting_samples,
        n_states=args.n_states,
        n_actions=args.n_actions,
        branching=args.branching,
    )
    if args.pairs:
        config.pairs = args.pairs
    if (config.behaviour, config.target) not in config.pairs:
        config.pairs = [(config.behaviour, config.target), *config.pairs]
    out = Path(config.out)
    out.mkdir(parents=True, exist_ok=True)
    start = time.perf_counter()
    timings: dict[str, float] = {}

    def clock(section: str, begin: float) -> None:
        timings[section] = timings.get(section, 0.0) + time.perf_counter() - begin

    setups = [build_env(spec, config) for spec in config.envs]
    results: dict[str, object] = {"setups": setups}
    diagnostics, meeting, operators, evaluation = {}, {}, {}, {}
    rng = np.random.default_rng(config.seed)
    for setup in setups:
        print(f"[{setup.tag}] {setup.mdp.n_states} states x {setup.mdp.n_actions} actions", flush=True)
        if "diagnostics" in args.sections or "lemma2" in args.sections:
            begin = time.perf_counter()
            diagnostics[setup.tag] = write_diagnostics(setup, config, diagnostics_results(setup), out)
            clock("diagnostics", begin)
        if "meeting" in args.sections:
            begin = time.perf_counter()
            meeting[setup.tag] = write_meeting(setup, *meeting_results(setup, config, rng), out)
            clock("meeting", begin)
        if "operators" in args.sections:
            begin = time.perf_counter()
            operators[setup.tag] = write_operators(setup, config, operators_frame(setup, config), out)
            clock("operators", begin)
        if "evaluation" in args.sections:
            begin = time.perf_counter()
            evaluation[setup.tag] = write_evaluation(setup, config, evaluation_frame(setup, config), out)
            clock("evaluation", begin)
    if diagnostics:
        results["diagnostics"] = diagnostics
    if "lemma2" in args.sections:
        begin = time.perf_counter()
        results["lemma2"] = write_lemma2(setups, *lemma2_results(setups, diagnostics), out)
        clock("lemma2", begin)
    for key, value in (("meeting", meeting), ("operators", operators), ("evaluation", evaluation)):
        if value:
            results[key] = value
    timings["total"] = time.perf_counter() - start
    command = "python -m sb3_t4.tabular " + shlex.join(argv)
    path = write_summary(config, results, out, command.strip(), timings, blas)
    print(f"wrote {path} ({timings['total']:.1f} s)", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
