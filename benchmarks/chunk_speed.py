"""
Speed of sequence sampling: SACMultiStep / TD3MultiStep with ``chunk_length`` C against SB3's SAC / TD3 (fused Adam,
the multi-step classes' default optimizer) on one CPU thread, by K (``cap_length``), C (``chunk_length``), operator
and batch size.

The protocol is ``speed.py``'s (whose classes and timers it reuses): every model first collects ``learning_starts``
uniformly random steps (untimed); then, per round, ``learn(steps, reset_num_timesteps=False)`` is timed (env steps:
acting, storing and one gradient step per env step) and ``train(train_steps, batch_size)`` called directly (gradient
steps only). The configurations of one (backbone, batch size, K) group run in a freshly shuffled order between two
runs of SB3's backbone, and each ratio is the row's time per step over the mean of those two runs in the same round;
ratios are medians over rounds (quartiles in brackets).

The network floor of a row: after the rounds, ``train(profile_steps)`` runs with the target networks' passes inside
``_multistep_target`` timed and their rows counted; the time of each pass is fitted as ``a + b * rows`` over the
group's rows, and the floor is (SB3's train time + ``b`` x the rows beyond SB3's one per segment) / SB3's train time:
the gradient-step ratio the row would have if everything but its target-network work were free.

It writes its tables into ``speed.md`` between two markers (``speed.py`` keeps that section when it rewrites the
file) and the numbers to ``speed_chunks.csv``. Usage (the command that produced them)::

    python benchmarks/chunk_speed.py --env Hopper-v5 --steps 30 --train-steps 30 --repeats 6 \
        --batch-sizes 100 256 --cap-lengths 5 20 --chunk-lengths 1 4 8 16 --algos sac td3
"""

from __future__ import annotations

import argparse
import csv
import os
import platform
import random
import sys
import time
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import stable_baselines3
import torch as th

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import speed

import sb3_t4
from sb3_t4.reporting import cpu_model

BEGIN, END = "<!-- chunk_speed: begin -->", "<!-- chunk_speed: end -->"
OPERATORS = ("pql", "retrace", "t4", "t4_coupling")
#: Goals at batch 256 (time per step / SB3's, same optimizer), by backbone and K, for retrace and t4 (both proxies).
GOALS = {"sac": {5: 1.2, 20: 1.5}, "td3": {5: 1.3, 20: 1.7}}


@dataclass
class Row:
    algo: str
    batch_size: int
    k: int
    key: str  # "base" or "<operator>@<C>"
    model: Any = None
    learn: list[float] = field(default_factory=list)
    train: list[float] = field(default_factory=list)
    learn_ref: list[float] = field(default_factory=list)
    train_ref: list[float] = field(default_factory=list)
    rows: dict[str, float] = field(default_factory=dict)  # network rows per segment in the targets, by pass
    pass_ms: dict[str, float] = field(default_factory=dict)  # ms per gradient step of each target pass
    trace_length: float = float("nan")

    @property
    def operator(self) -> str:
        return self.key.split("@")[0]

    @property
    def chunk_length(self) -> int:
        return int(self.key.split("@")[1]) if "@" in self.key else 0

    @property
    def name(self) -> str:
        label = "SAC" if self.algo == "sac" else "TD3"
        if self.key == "base":
            return f"SB3 {label} (fused Adam)"
        operator = "t4 (coupling)" if self.operator == "t4_coupling" else self.operator
        return f"{label}MultiStep {operator}, C = {self.chunk_length}"


def make_model(row: Row, args: argparse.Namespace) -> Any:
    margs = argparse.Namespace(**{**vars(args), "cap_length": row.k})
    if row.key == "base":
        return speed.make_model(row.algo, "base", args.env, row.batch_size, margs)
    model = speed.make_model(row.algo, row.operator, args.env, row.batch_size, margs)
    model.chunk_length = row.chunk_length  # (a plain attribute: read by every _sample_segments call)
    return model


def timed_round(row: Row, args: argparse.Namespace) -> None:
    learn, train = speed.learn_and_train_seconds(row.model, args.steps, args.train_steps, row.batch_size)
    row.learn.append(learn)
    row.train.append(train)


def profile(row: Row, args: argparse.Namespace) -> None:
    """The target passes' time and rows per segment over ``profile_steps`` gradient steps."""
    timers = speed.Timers()
    speed.instrument(row.model, timers)
    logger = speed.CaptureLogger()
    row.model.set_logger(logger)
    logger.capturing = True
    row.model.train(gradient_steps=args.profile_steps, batch_size=row.batch_size)
    timers.unwrap()
    lengths = logger.captured["train/trace_length"]
    row.trace_length = float(np.mean(lengths)) if lengths else float("nan")
    for network, path in speed.TARGET_PASSES[row.algo].items():
        # every call of that network made inside _multistep_target, whichever hook made it
        outer, call = path.split(" > ")
        paths = [p for p in timers.total if p.startswith(outer + " > ") and p.endswith(" > " + call)]
        row.rows[network] = sum(timers.rows.get(p, 0) for p in paths) / args.profile_steps / row.batch_size
        row.pass_ms[network] = sum(timers.total[p] for p in paths) / args.profile_steps * 1000


def floors(group: list[Row]) -> dict[str, float]:
    """The network floor of every multi-step row of a group (see the module docstring)."""
    base = next(r for r in group if r.key == "base")
    rows = [r for r in group if r.key != "base"]
    base_ms = float(np.median(base.train)) * 1000
    extra = {r.key: 0.0 for r in rows}
    for network in ("critic", "actor"):
        points = [(r.rows[network] * r.batch_size, r.pass_ms[network]) for r in rows if r.rows.get(network, 0) > 0]
        if len({x for x, _ in points}) < 2:
            continue
        slope = float(np.polyfit([x for x, _ in points], [y for _, y in points], 1)[0])  # ms per row
        for r in rows:
            extra[r.key] += slope * max(r.rows.get(network, 0.0) - 1.0, 0.0) * r.batch_size
    return {key: (base_ms + value) / base_ms for key, value in extra.items()}


def yes_no(met: bool) -> str:
    return "yes" if met else "**no**"


def report(groups: dict[tuple[str, int, int], list[Row]], args: argparse.Namespace, command: str, elapsed: float) -> str:
    lines = [
        BEGIN,
        "",
        "## Sequence sampling (`chunk_length`): speed by K and C",
        "",
        f"Command: `{command}`",
        "",
        f"- versions: python {platform.python_version()}, torch {th.__version__}, stable-baselines3 "
        f"{stable_baselines3.__version__}, sb3_t4 {sb3_t4.__version__}; CPU: {cpu_model()}, {os.cpu_count()} CPU(s), "
        f"`torch.set_num_threads({args.threads})`; env {args.env}; `net_arch=[256, 256]`; lambda 0.7; TD3 with "
        f"`NormalActionNoise(0, {args.td3_noise})`; buffer {args.buffer_size}, `learning_starts={args.learning_starts}`",
        f"- protocol: `speed.py`'s, {args.repeats} rounds per (backbone, batch size, K) group, `learn({args.steps})` "
        f"then `train({args.train_steps})` per row and round, rows shuffled between two SB3 runs; ratio = time per step "
        "/ the mean of the two SB3 (fused Adam) runs of the same round (median over rounds, quartiles in brackets); "
        "same optimizer in every row (fused Adam)",
        "- C = 1 is the i.i.d. sampler (every row's target inputs evaluated per row); C > 1 samples the batch as "
        "ceil(B / C) chunks of C consecutive starts and evaluates each stored step of the batch once",
        f"- rows / segment: rows through the twin target critic and the target actor inside `_multistep_target` per "
        f"sampled segment (SB3: 1 and 1), over `train({args.profile_steps})` after the rounds; floor: the gradient-step "
        "ratio left if everything but that target-network work were free (module docstring)",
        "- goals (batch 256, same optimizer): SAC t4 and retrace <= 1.2 at K = 5 and <= 1.5 at K = 20; TD3 <= 1.3 and "
        "<= 1.7 (t4 coupling held to t4's goal); met is judged on the env-step ratio and on the gradient-step ratio",
        f"- total wall time: {elapsed / 60:.1f} min{'; ' + args.note if args.note else ''}",
        "",
    ]
    for (algo, batch_size, k), group in groups.items():
        floor = floors(group)
        lines += [
            f"### {algo.upper()}, batch {batch_size}, K = {k}",
            "",
            "| configuration | env step ratio | grad step ratio | train ms/grad step | critic rows / segment "
            "| actor rows / segment | floor (grad step) | goal | goal met (env / grad) | goal minus floor | trace length |",
            "|---|---:|---:|---:|---:|---:|---:|---:|:---:|---:|---:|",
        ]
        for row in group:
            learn = speed.paired_ratio(row.learn, row.learn_ref)
            train = speed.paired_ratio(row.train, row.train_ref)
            goal = GOALS[algo].get(k) if batch_size == 256 and row.operator in ("retrace", "t4", "t4_coupling") else None
            met = "" if goal is None else f"{yes_no(learn[0] <= goal)} / {yes_no(train[0] <= goal)}"
            f = floor.get(row.key)
            gap = "" if goal is None or f is None else f"{goal - f:+.2f}"
            critic, actor = row.rows.get("critic", 1.0), row.rows.get("actor", 1.0)
            lines.append(
                f"| {row.name} | {learn[0]:.2f} ({learn[1]:.2f}-{learn[2]:.2f}) "
                f"| {train[0]:.2f} ({train[1]:.2f}-{train[2]:.2f}) "
                f"| {1000 * float(np.median(row.train)):.2f} | {critic:.2f} | {actor:.2f} "
                f"| {'' if f is None else f'{f:.2f}'} | {'' if goal is None else goal} | {met} | {gap} "
                f"| {'' if row.key == 'base' else f'{row.trace_length:.2f}'} |"
            )
        lines.append("")
    lines += [END, ""]
    return "\n".join(lines)


def write(groups: dict[tuple[str, int, int], list[Row]], args: argparse.Namespace, command: str, elapsed: float) -> None:
    section = report(groups, args, command, elapsed)
    out = Path(args.out)
    text = out.read_text() if out.exists() else ""
    if BEGIN in text and END in text:
        text = text[: text.index(BEGIN)] + section + text[text.index(END) + len(END) :].lstrip("\n")
    else:
        text = text.rstrip("\n") + "\n\n" + section
    out.write_text(text)
    with open(Path(args.csv), "w", newline="") as file:
        writer = csv.writer(file)
        writer.writerow(
            [
                "algo",
                "batch_size",
                "cap_length",
                "operator",
                "chunk_length",
                "env_step_ratio",
                "grad_step_ratio",
                "train_ms",
                "critic_rows",
                "actor_rows",
                "floor",
                "trace_length",
            ]
        )
        for (algo, batch_size, k), group in groups.items():
            floor = floors(group)
            for row in group:
                writer.writerow(
                    [
                        algo,
                        batch_size,
                        k,
                        row.operator,
                        row.chunk_length,
                        round(speed.paired_ratio(row.learn, row.learn_ref)[0], 4),
                        round(speed.paired_ratio(row.train, row.train_ref)[0], 4),
                        round(1000 * float(np.median(row.train)), 4),
                        round(row.rows.get("critic", 1.0), 4),
                        round(row.rows.get("actor", 1.0), 4),
                        round(floor.get(row.key, 1.0), 4),
                        round(row.trace_length, 4),
                    ]
                )


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0] if __doc__ else None)
    parser.add_argument("--env", default="Hopper-v5")
    parser.add_argument("--steps", type=int, default=30)
    parser.add_argument("--train-steps", type=int, default=30)
    parser.add_argument("--repeats", type=int, default=6)
    parser.add_argument("--batch-sizes", type=int, nargs="+", default=[100, 256])
    parser.add_argument("--cap-lengths", type=int, nargs="+", default=[5, 20])
    parser.add_argument("--chunk-lengths", type=int, nargs="+", default=[1, 4, 8, 16])
    parser.add_argument("--operators", nargs="+", choices=OPERATORS, default=list(OPERATORS))
    parser.add_argument("--algos", nargs="+", choices=["sac", "td3"], default=["sac", "td3"])
    parser.add_argument("--learning-starts", type=int, default=2000)
    parser.add_argument("--buffer-size", type=int, default=100_000)
    parser.add_argument("--lambda", dest="lambda_", type=float, default=0.7)
    parser.add_argument("--td3-noise", type=float, default=0.1)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--profile-steps", type=int, default=30)
    parser.add_argument("--out", default="benchmarks/speed.md")
    parser.add_argument("--csv", default="benchmarks/speed_chunks.csv")
    parser.add_argument("--note", default="", help="the machine's conditions during the run, for the report")
    args = parser.parse_args(argv)
    command = "python " + " ".join([sys.argv[0], *(argv if argv is not None else sys.argv[1:])])
    th.set_num_threads(args.threads)
    warnings.filterwarnings("ignore")
    started = time.perf_counter()
    rng = random.Random(args.seed)
    groups: dict[tuple[str, int, int], list[Row]] = {}
    for algo in args.algos:
        for batch_size in args.batch_sizes:
            for k in args.cap_lengths:
                group = [Row(algo, batch_size, k, "base")]
                group += [Row(algo, batch_size, k, f"{op}@{c}") for op in args.operators for c in args.chunk_lengths]
                for row in group:  # one group's models at a time: built, filled, timed, profiled, dropped
                    row.model = make_model(row, args)
                    row.model.set_logger(speed.CaptureLogger())
                    row.model.learn(args.learning_starts)
                    row.model.learn(max(50, args.steps), reset_num_timesteps=False)
                base, others = group[0], group[1:]
                for round_ in range(args.repeats):
                    rng.shuffle(others)
                    timed_round(base, args)
                    for row in others:
                        timed_round(row, args)
                    timed_round(base, args)
                    learn_ref, train_ref = float(np.mean(base.learn[-2:])), float(np.mean(base.train[-2:]))
                    for row in others:
                        row.learn_ref.append(learn_ref)
                        row.train_ref.append(train_ref)
                    print(f"{algo} B={batch_size} K={k} round {round_} ({time.perf_counter() - started:.0f} s)", flush=True)
                for row in group:
                    if row.key != "base":
                        profile(row, args)
                    row.model = None
                groups[(algo, batch_size, k)] = [group[0], *sorted(group[1:], key=lambda r: (r.operator, r.chunk_length))]
                write(groups, args, command, time.perf_counter() - started)
    print(f"wrote {args.out} in {(time.perf_counter() - started) / 60:.1f} min", flush=True)


if __name__ == "__main__":
    main()
