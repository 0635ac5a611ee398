"""
Torch ops per gradient step of SACMultiStep and TD3MultiStep, and the chunked goals at K = 5 (batch 256, C = 8).

It measures whichever ``sb3_t4`` is first on the path, so that one script gives the numbers of two revisions (the
commands below). Rows, per backbone (SAC, TD3; ``net_arch=[256, 256]``, TD3 with ``NormalActionNoise(0, 0.1)``, the
models of ``speed.py``): SB3's backbone with the fused Adam, the multi-step class with ``one_step`` and with ``t4``
(the paper's proxy, lambda 0.7) at chunk length 1 and 8.

- **torch ops per gradient step**: the aten operators dispatched while ``train(1, batch_size)`` runs (forward,
  backward and optimizer; ``target_trace.OpCounter``, a ``TorchDispatchMode``), the mean over ``--op-steps`` calls
  (an even number: TD3 updates its actor every second step) after two gradient steps that create the optimizers' state.
  A count, independent of the machine's speed.
- **time ratios**: ``speed.py``'s protocol. Every model first collects ``learning_starts`` random steps (untimed); per
  round, the rows run in a freshly shuffled order between two runs of ``one_step`` (the reference), each timing
  ``learn(steps)`` (env steps: acting, storing, one gradient step each) then ``train(train_steps)`` (gradient steps
  only). A ratio is the row's time per step over the mean of the round's two reference runs; the ratio to SB3 is over
  SB3's run of the same round. Medians over rounds, quartiles in brackets.
- **goals** (the chunked K = 5 goals of the sequence sampler): SAC t4 at C = 8 <= 1.2x, TD3 t4 at C = 8 <= 1.3x
  ``one_step``'s time per step, judged on env steps and on gradient steps.

It writes its section into ``speed.md`` between two markers (``speed.py`` keeps it); ``--append`` adds the run's
tables to that section. Usage (the commands that produced it: first the revision before the backbone registry,
extracted with ``git archive``, then this one)::

    git archive 214e8c9 sb3_t4 | tar -x -C /tmp/before34 && PYTHONPATH=/tmp/before34 python benchmarks/step_ops.py \\
        --title "before the backbone registry (214e8c9)" --repeats 3 --steps 10 --train-steps 10
    python benchmarks/step_ops.py --title "after: this revision" --repeats 5 --steps 10 --train-steps 10 --append
"""

from __future__ import annotations

import argparse
import os
import platform
import random
import shlex
import sys
import time
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import stable_baselines3
import torch as th
from stable_baselines3.common.logger import Logger

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import speed
from target_trace import OpCounter

import sb3_t4
from sb3_t4.reporting import write_marked_section

BEGIN, END = "<!-- step_ops: begin -->", "<!-- step_ops: end -->"
TITLE = "## Torch ops per gradient step, and the chunked goals at K = 5 (SAC, TD3)"
ROWS = ("base", "one_step@1", "t4@1", "t4@8")
GOALS = {"sac": 1.2, "td3": 1.3}  # t4 at C = 8, over one_step
LABELS = {"sac": ("SB3 SAC", "SACMultiStep"), "td3": ("SB3 TD3", "TD3MultiStep")}


@dataclass
class Row:
    algo: str
    key: str
    model: Any = None
    ops: float = float("nan")
    learn: list[float] = field(default_factory=list)  # s per env step, one per run
    train: list[float] = field(default_factory=list)  # s per gradient step, one per run

    @property
    def name(self) -> str:
        base, multistep = LABELS[self.algo]
        if self.key == "base":
            return f"{base} (fused Adam)"
        operator, chunk = self.key.split("@")
        return f"{multistep} {operator}, C = {chunk}"


def make(row: Row, args: argparse.Namespace) -> Any:
    if row.key == "base":
        return speed.make_model(row.algo, "base", args.env, args.batch_size, args)
    operator, chunk = row.key.split("@")
    model = speed.make_model(row.algo, operator, args.env, args.batch_size, args)
    model.chunk_length = int(chunk)  # a plain attribute, read by every _sample_segments call (as chunk_speed.py)
    return model


def timed(row: Row, args: argparse.Namespace) -> None:
    learn, train = speed.learn_and_train_seconds(row.model, args.steps, args.train_steps, args.batch_size)
    row.learn.append(learn)
    row.train.append(train)


def count_ops(row: Row, args: argparse.Namespace) -> float:
    row.model.train(gradient_steps=2, batch_size=args.batch_size)  # the optimizers' first steps create their state
    counts = []
    for _ in range(args.op_steps):
        counter = OpCounter()
        with counter:
            row.model.train(gradient_steps=1, batch_size=args.batch_size)
        counts.append(counter.total)
    return float(np.mean(counts))


def ratios(values: list[float], reference: list[float]) -> tuple[float, float, float]:
    r = np.asarray(values) / np.asarray(reference)
    q1, q2, q3 = np.percentile(r, [25, 50, 75])
    return float(q2), float(q1), float(q3)


def fmt(r: tuple[float, float, float]) -> str:
    return f"{r[0]:.2f} ({r[1]:.2f}-{r[2]:.2f})"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--env", default="Hopper-v5")
    parser.add_argument("--algos", nargs="+", choices=list(LABELS), default=list(LABELS))
    parser.add_argument("--batch-size", type=int, default=256)
    parser.add_argument("--cap-length", type=int, default=5)
    parser.add_argument("--steps", type=int, default=20)
    parser.add_argument("--train-steps", type=int, default=20)
    parser.add_argument("--repeats", type=int, default=6)
    parser.add_argument("--op-steps", type=int, default=6)
    parser.add_argument("--learning-starts", type=int, default=2000)
    parser.add_argument("--buffer-size", type=int, default=100_000)
    parser.add_argument("--lambda", dest="lambda_", type=float, default=0.7)
    parser.add_argument("--td3-noise", type=float, default=0.1)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--title", required=True, help="the revision measured, for the section's heading")
    parser.add_argument(
        "--note",
        default="the machine ran two long training processes and other jobs on its 2 cores: read the ratios, taken "
        "within a round",
    )
    parser.add_argument("--out", type=Path, default=Path(__file__).with_name("speed.md"))
    parser.add_argument("--append", action="store_true", help="add this run's tables to the section instead of replacing it")
    args = parser.parse_args(argv)
    th.set_num_threads(1)
    warnings.filterwarnings("ignore")
    started = time.perf_counter()
    command = "python benchmarks/step_ops.py " + " ".join(shlex.quote(a) for a in (argv if argv is not None else sys.argv[1:]))
    package = Path(sb3_t4.__file__).resolve().parent
    if package.parent != Path(__file__).resolve().parents[1]:  # another revision's code, on the path before this one
        command = f"PYTHONPATH={package.parent} {command}"
    lines = [
        f"### {args.title}",
        "",
        f"Command: `{command}`",
        "",
        f"- sb3_t4 from `{package}`; python {platform.python_version()}, torch "
        f"{th.__version__}, stable-baselines3 {stable_baselines3.__version__}; CPU: {speed.cpu_model()}, "
        f"{os.cpu_count()} CPU(s), `torch.set_num_threads(1)`; env {args.env}, batch {args.batch_size}, "
        f"K = {args.cap_length}, lambda {args.lambda_}, `net_arch=[256, 256]`, TD3 with "
        f"`NormalActionNoise(0, {args.td3_noise})`",
        f"- protocol: the module docstring; {args.repeats} rounds of `learn({args.steps})` then `train({args.train_steps})` "
        f"per row; torch ops: mean over {args.op_steps} calls of `train(1)`; {args.note}",
    ]
    tables = []
    for algo in args.algos:
        rows = [Row(algo, key) for key in ROWS]
        for row in rows:
            row.model = make(row, args)
            row.model.set_logger(Logger(folder=None, output_formats=[]))
            row.model.learn(args.learning_starts)  # warm-up: random actions, no update
            row.ops = count_ops(row, args)
            print(f"{row.name}: {row.ops:.0f} torch ops per gradient step", flush=True)
        reference = rows[1]  # one_step, C = 1
        others = [row for row in rows if row is not reference]
        learn_ref: list[float] = []
        train_ref: list[float] = []
        for _ in range(args.repeats):
            random.shuffle(others)
            timed(reference, args)
            for row in others:
                timed(row, args)
            timed(reference, args)
            learn_ref.append(float(np.mean(reference.learn[-2:])))
            train_ref.append(float(np.mean(reference.train[-2:])))
        base = rows[0]
        table = [
            f"#### {LABELS[algo][1]}",
            "",
            "| configuration | torch ops / grad step | train ms/grad step | grad step / one_step | env step / one_step "
            "| grad step / SB3 | env step / SB3 | goal | goal met (env / grad) |",
            "|---|---:|---:|---:|---:|---:|---:|---:|:---:|",
        ]
        for row in rows:
            if row is reference:
                learn, train = (1.0, 1.0, 1.0), (1.0, 1.0, 1.0)
                learn_sb3 = ratios(learn_ref, base.learn)
                train_sb3 = ratios(train_ref, base.train)
                ms = float(np.median(train_ref)) * 1000
            else:
                learn, train = ratios(row.learn, learn_ref), ratios(row.train, train_ref)
                learn_sb3, train_sb3 = ratios(row.learn, base.learn), ratios(row.train, base.train)
                ms = float(np.median(row.train)) * 1000
            goal = GOALS[algo] if row.key == "t4@8" else None
            met = "" if goal is None else " / ".join("yes" if r[0] <= goal else "**no**" for r in (learn, train))
            table.append(
                f"| {row.name} | {row.ops:.0f} | {ms:.2f} | {fmt(train)} | {fmt(learn)} | {fmt(train_sb3)} "
                f"| {fmt(learn_sb3)} | {'' if goal is None else goal} | {met} |"
            )
        tables += [*table, ""]
        print("\n".join(table), flush=True)
    lines.append(f"- total wall time: {(time.perf_counter() - started) / 60:.1f} min")
    text = "\n".join([*lines, "", *tables]).rstrip("\n")
    write_section(args.out, text, append=args.append)
    return 0


def write_section(path: Path, tables: str, append: bool = False) -> None:
    """``tables`` as this script's section of ``path`` (between :data:`BEGIN` and :data:`END`), or added to it."""
    write_marked_section(path, tables, BEGIN, END, TITLE, append=append)


if __name__ == "__main__":
    sys.exit(main())
