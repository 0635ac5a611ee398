"""
Speed of CrossQMultiStep against sb3-contrib's CrossQ on one CPU thread (or one GPU with ``--device cuda``), and the
price of a CrossQ comparison from the measured step times.

Rows (one task, one batch size, one critic width): sb3-contrib's ``CrossQ`` as a user gets it (its Adam) and with the
fused Adam of the same settings (the multi-step class's default, and the reference of every ratio), CrossQ's
``n_steps`` (its Adam, as RL Zoo's ``crossq`` runs it), ``CrossQMultiStep`` with ``one_step``, ``nstep``
(K = ``n_steps``) and ``t4`` and ``retrace`` (K = 5) at chunk lengths 1 and 8, and SB3's SAC (fused Adam,
``net_arch=[256, 256]``) for scale.

Protocol (``speed.py``'s): every model first collects ``learning_starts`` uniformly random steps (untimed); per round
the rows run in a freshly shuffled order between two runs of the reference (CrossQ, fused Adam), each timing
``learn(steps, reset_num_timesteps=False)`` (env steps: acting, storing, one gradient step each) and then
``train(train_steps, batch_size)`` called directly (gradient steps only); a ratio is the row's time per step over the
mean of the two reference runs of its round (median over rounds, quartiles in brackets).

Rows of the joint pass: the rows the critics' batch renormalisation sees in training mode per update (CrossQ: ``2 B``),
counted over the rounds. Floor: the gradient-step ratio the row would have if everything but the extra critic rows were
free: ``(T_ref + b * (rows - 2 B)) / T_ref``, ``b`` the slope of the time of one training-mode forward and backward
pass of the critics fitted as ``a + b * n`` over passes on ``n`` random rows (same network; after every round, at
``2 B`` and at each row's mean count).

Counts, after the rounds: the torch (aten) ops dispatched (``target_trace.OpCounter``) and the FLOPs
(``torch.utils.flop_counter.FlopCounterMode``) per env step of ``learn`` and per gradient step of ``train``, and the
environment's own CPU time per step. The price of the comparison (CrossQ, CrossQ ``n_steps=3``, CrossQ-T4; 5 seeds;
100k steps) is given on this CPU from the measured CPU (process) time per env step, and on one GPU as an estimate from
those counts (each op at :data:`GPU_OP_US`, each FLOP at :data:`GPU_FLOPS`), unless ``--device cuda`` measures it.

It writes its section into ``speed.md`` between two markers (``speed.py`` keeps it when it rewrites the file); with
``--append``, the run's tables are added to that section. Usage (the commands that produced it)::

    python benchmarks/crossq_speed.py --env Walker2d-v5 --critic 1024 --rows crossq_default crossq_nstep one_step@1 \
        t4@1 t4@8 sac --repeats 2 --steps 3 --train-steps 3
    python benchmarks/crossq_speed.py --env Walker2d-v5 --critic 2048 --rows crossq_default crossq_nstep t4@1 \
        --repeats 2 --steps 3 --train-steps 3 --append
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

import gymnasium as gym
import numpy as np
import sb3_contrib
import stable_baselines3
import torch as th
from sb3_contrib import CrossQ
from sb3_contrib.common.torch_layers import BatchRenorm
from stable_baselines3 import SAC
from stable_baselines3.common.logger import Logger
from torch.utils.flop_counter import FlopCounterMode

import sb3_t4
from sb3_t4 import CrossQMultiStep
from sb3_t4.reporting import cpu_model, write_marked_section

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from target_trace import OpCounter

#: Row key -> label; ``op@C`` rows are CrossQMultiStep with that operator and chunk length.
ROWS = {
    "crossq": "sb3-contrib CrossQ (fused Adam)",
    "crossq_default": "sb3-contrib CrossQ (its Adam)",
    "crossq_nstep": "sb3-contrib CrossQ n_steps=3 (its Adam)",
    "one_step@1": "CrossQMultiStep one_step",
    "nstep@1": "CrossQMultiStep nstep, K = 3",
    "t4@1": "CrossQMultiStep t4, C = 1",
    "t4@8": "CrossQMultiStep t4, C = 8",
    "retrace@1": "CrossQMultiStep retrace, C = 1",
    "retrace@8": "CrossQMultiStep retrace, C = 8",
    "sac": "SB3 SAC, net_arch=[256, 256] (fused Adam)",
}
N_STEPS = 3
#: The comparison priced from the measurements: (row, label), seeds, env steps per run.
COMPARISON = (("crossq_default", "CrossQ"), ("crossq_nstep", "CrossQ n_steps=3"), ("t4@1", "CrossQ-T4"))
SEEDS, STEPS = 5, 100_000
#: The GPU estimate's assumptions (no GPU was measured): eager PyTorch pays about 5 to 15 us of CPU-side dispatch and
#: launch per torch op (10 central), and an H100-class GPU computes fp32 matrix products at about 30 TFLOP/s (about half
#: of the H100 SXM's 67 TFLOP/s peak; PyTorch's default fp32 matrix products do not use TF32).
GPU_OP_US = (5.0, 10.0, 15.0)
GPU_FLOPS = 30e12
BEGIN, END = "<!-- crossq_speed: begin -->", "<!-- crossq_speed: end -->"
TITLE = "## CrossQ: CrossQMultiStep against sb3-contrib's CrossQ"


@dataclass
class Row:
    key: str
    model: Any = None
    learn: list[float] = field(default_factory=list)  # s per env step
    train: list[float] = field(default_factory=list)  # s per gradient step
    learn_ref: list[float] = field(default_factory=list)
    train_ref: list[float] = field(default_factory=list)
    joint_rows: list[int] = field(default_factory=list)  # rows of the critics' training-mode pass, per update
    trace_length: list[float] = field(default_factory=list)
    learn_cpu: list[float] = field(default_factory=list)  # CPU (process) s per env step, every run of the row
    train_cpu: list[float] = field(default_factory=list)  # CPU (process) s per gradient step
    counts: dict[str, float] = field(default_factory=dict)  # torch ops and FLOPs per env step and per gradient step


def make_model(key: str, args: argparse.Namespace) -> Any:
    env = gym.make(args.env)
    net = dict(net_arch=dict(pi=[256, 256], qf=[args.critic, args.critic]))
    common: dict[str, Any] = dict(
        learning_starts=args.learning_starts,
        batch_size=args.batch_size,
        buffer_size=args.buffer_size,
        seed=args.seed,
        device=args.device,
        verbose=0,
    )
    fused = dict(optimizer_kwargs=dict(betas=(0.5, 0.999), fused=True))  # CrossQ's Adam, fused
    if key == "sac":
        return SAC("MlpPolicy", env, policy_kwargs=dict(net_arch=[256, 256], optimizer_kwargs=dict(fused=True)), **common)
    if key == "crossq_default":
        return CrossQ("MlpPolicy", env, policy_kwargs=net, **common)
    if key == "crossq":
        return CrossQ("MlpPolicy", env, policy_kwargs=dict(net, **fused), **common)
    if key == "crossq_nstep":
        return CrossQ("MlpPolicy", env, n_steps=N_STEPS, policy_kwargs=net, **common)
    operator, chunk = key.split("@")
    k = N_STEPS if operator == "nstep" else args.cap_length
    return CrossQMultiStep(
        "MlpPolicy", env, operator=operator, cap_length=k, chunk_length=int(chunk), lambda_=0.7, policy_kwargs=net, **common
    )


def first_batch_renorm(model: Any) -> BatchRenorm | None:
    critic = getattr(model, "critic", None)
    layers = [] if critic is None else [m for m in critic.modules() if isinstance(m, BatchRenorm)]
    return layers[0] if layers else None


class Captured(Logger):
    def __init__(self) -> None:
        super().__init__(folder=None, output_formats=[])
        self.lengths: list[float] = []

    def record(self, key: str, value: Any, exclude: Any = None) -> None:
        if key == "train/trace_length":
            self.lengths.append(float(value))
        super().record(key, value, exclude)


def timed(row: Row, args: argparse.Namespace, ref: tuple[float, float] | None) -> tuple[float, float]:
    model = row.model
    layer = first_batch_renorm(model)
    seen: list[int] = []
    hook = None
    if layer is not None:
        hook = layer.register_forward_pre_hook(lambda m, a: seen.append(a[0].shape[0]) if m.training else None)
    logger = Captured()
    model.set_logger(logger)
    start, cpu = time.perf_counter(), time.process_time()
    model.learn(args.steps, reset_num_timesteps=False)
    learn = (time.perf_counter() - start) / args.steps
    row.learn_cpu.append((time.process_time() - cpu) / args.steps)
    start, cpu = time.perf_counter(), time.process_time()
    model.train(gradient_steps=args.train_steps, batch_size=args.batch_size)
    train = (time.perf_counter() - start) / args.train_steps
    row.train_cpu.append((time.process_time() - cpu) / args.train_steps)
    if hook is not None:
        hook.remove()
    row.joint_rows += seen
    row.trace_length += logger.lengths
    if ref is not None:
        row.learn.append(learn)
        row.train.append(train)
        row.learn_ref.append(ref[0])
        row.train_ref.append(ref[1])
    return learn, train


def count(row: Row, args: argparse.Namespace) -> None:
    """Torch (aten) ops and FLOPs per env step of ``learn`` and per gradient step of ``train``: what a GPU run pays."""
    for part, steps, call in (
        ("learn", args.steps, lambda: row.model.learn(args.steps, reset_num_timesteps=False)),
        ("train", args.train_steps, lambda: row.model.train(gradient_steps=args.train_steps, batch_size=args.batch_size)),
    ):
        ops, flops = OpCounter(), FlopCounterMode(display=False)
        with ops, flops:
            call()
        row.counts[f"ops_{part}"] = ops.total / steps
        row.counts[f"flops_{part}"] = flops.get_total_flops() / steps


def env_step_ms(env_id: str, steps: int = 1000) -> float:
    """CPU ms of one step of the environment alone (uniformly random actions, resets included; process time, which the
    machine's other jobs do not inflate)."""
    env = gym.make(env_id)
    env.reset(seed=0)
    env.action_space.seed(0)
    start = time.process_time()
    for _ in range(steps):
        _, _, terminated, truncated, _ = env.step(env.action_space.sample())
        if terminated or truncated:
            env.reset()
    return (time.process_time() - start) / steps * 1000


def gpu_ms(row: Row, env_ms: float, op_us: float) -> float:
    """The estimated ms per env step on one GPU: the env on the CPU, every torch op launched, every FLOP computed."""
    return env_ms + row.counts["ops_learn"] * op_us / 1000 + row.counts["flops_learn"] / GPU_FLOPS * 1000


def critic_pass_ms(model: Any, rows: int, repeats: int = 3) -> float:
    """ms of one training-mode forward and backward pass of the critics on ``rows`` random pairs (running stats kept)."""
    critic = model.critic
    obs_dim = int(np.prod(model.observation_space.shape))
    act_dim = int(np.prod(model.action_space.shape))
    saved = [b.clone() for b in critic.buffers()]
    obs = th.randn(rows, obs_dim, device=model.device)
    actions = th.rand(rows, act_dim, device=model.device) * 2 - 1
    times = []
    critic.set_bn_training_mode(True)
    for _ in range(repeats + 1):
        start = time.perf_counter()
        loss = th.cat(critic(obs, actions), dim=1).sum()
        loss.backward()
        if model.device.type == "cuda":
            th.cuda.synchronize()
        times.append(time.perf_counter() - start)
    critic.set_bn_training_mode(False)
    critic.zero_grad()
    for buffer, value in zip(critic.buffers(), saved, strict=True):
        buffer.copy_(value)
    return float(np.median(times[1:])) * 1000


def quartiles(values: list[float]) -> str:
    q1, q2, q3 = np.percentile(values, [25, 50, 75])
    return f"{q2:.2f} ({q1:.2f}-{q3:.2f})"


def measure(args: argparse.Namespace) -> tuple[Row, list[Row], list[tuple[int, float]]]:
    """
    The timed rounds (the module docstring's protocol): the reference row (CrossQ), the other rows, and the critics'
    training-mode passes as ``(rows, ms)``.
    """
    reference = Row("crossq")
    reference.model = make_model("crossq", args)
    rows = [Row(key) for key in args.rows if key != "crossq"]
    for row in [reference, *rows]:
        row.model = row.model or make_model(row.key, args)
        row.model.set_logger(Logger(folder=None, output_formats=[]))
        row.model.learn(args.learning_starts)  # the warm-up: random actions, no update
    passes: list[tuple[int, float]] = []  # (rows, ms) of the critics' training-mode pass
    for _ in range(args.repeats):
        random.shuffle(rows)
        first = timed(reference, args, None)
        results = [(row, timed(row, args, None)) for row in rows]
        last = timed(reference, args, None)
        ref = ((first[0] + last[0]) / 2, (first[1] + last[1]) / 2)
        reference.learn.append(ref[0])
        reference.train.append(ref[1])
        for row, (learn, train) in results:
            row.learn.append(learn)
            row.train.append(train)
            row.learn_ref.append(ref[0])
            row.train_ref.append(ref[1])
        for row in [reference, *rows]:  # the critics' pass at this round's mean row count of every row
            seen = row.joint_rows[-args.train_steps :]
            if seen:
                n = round(float(np.mean(seen)))
                passes.append((n, critic_pass_ms(reference.model, n)))

    return reference, rows, passes


def price_lines(measured: dict[str, Row], env_ms: float) -> list[str]:
    """The report's price of the comparison (:data:`COMPARISON`): CPU core-hours as measured, GPU hours as estimated."""
    lo, mid, hi = GPU_OP_US
    lines = [
        "",
        f"Price of a comparison ({', '.join(label for _, label in COMPARISON)}; {SEEDS} seeds; "
        f"{STEPS // 1000}k env steps, one gradient step each; evaluations left out), one process per run. On this "
        "CPU: the measured CPU (process) time per env step, which the machine's other jobs inflate less than the "
        "wall time, as core-hours. On one GPU: **an estimate, not a measurement** (no GPU was measured): "
        f"per env step, the environment's measured time on the CPU, plus each torch op counted here at {mid:g} us of "
        f"dispatch and launch ({lo:g} to {hi:g} in brackets), plus the FLOPs counted here at {GPU_FLOPS / 1e12:g} "
        "TFLOP/s (fp32 on an H100-class GPU, about half its peak); it assumes nothing overlaps, and neither "
        "transfers nor synchronisations are priced. The ops are counted on this CPU, where torch's default Adam "
        "(the CrossQ rows') dispatches per parameter; on a GPU it takes its foreach implementation, with fewer ops:",
        "",
        "| run | CPU ms/env step | CPU hours per run | CPU core-hours (all seeds) | torch ops / env step "
        "| GFLOP / env step | GPU ms/step (estimate) | GPU hours, all seeds, one run at a time (estimate) |",
        "|---|---:|---:|---:|---:|---:|---:|---:|",
    ]
    cpu_total, gpu_total = 0.0, [0.0, 0.0, 0.0]
    for key, label in COMPARISON:
        row = measured[key]
        ms = float(np.median(row.learn_cpu)) * 1000
        hours = ms * STEPS / 1000 / 3600
        cpu_total += hours * SEEDS
        gpu = [gpu_ms(row, env_ms, us) for us in GPU_OP_US]
        gpu_hours = [g * STEPS / 1000 / 3600 * SEEDS for g in gpu]
        gpu_total = [t + g for t, g in zip(gpu_total, gpu_hours, strict=True)]
        lines.append(
            f"| {label} | {ms:.1f} | {hours:.1f} | {hours * SEEDS:.0f} | {row.counts['ops_learn']:.0f} "
            f"| {row.counts['flops_learn'] / 1e9:.1f} | {gpu[1]:.1f} ({gpu[0]:.1f}-{gpu[2]:.1f}) "
            f"| {gpu_hours[1]:.1f} ({gpu_hours[0]:.1f}-{gpu_hours[2]:.1f}) |"
        )
    lines.append(
        f"| total ({SEEDS * len(COMPARISON)} runs) | | | {cpu_total:.0f} | | | "
        f"| {gpu_total[1]:.1f} ({gpu_total[0]:.1f}-{gpu_total[2]:.1f}) |"
    )
    return lines


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--env", default="Walker2d-v5")
    parser.add_argument("--critic", type=int, default=1024, help="width of the critics' two layers (1024: contrib's)")
    parser.add_argument("--batch-size", type=int, default=256)
    parser.add_argument("--cap-length", type=int, default=5)
    parser.add_argument("--steps", type=int, default=6)
    parser.add_argument("--train-steps", type=int, default=6)
    parser.add_argument("--repeats", type=int, default=4)
    parser.add_argument("--learning-starts", type=int, default=2000)
    parser.add_argument("--buffer-size", type=int, default=100_000)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--rows", nargs="+", default=list(ROWS), choices=list(ROWS))
    parser.add_argument("--out", type=Path, default=Path(__file__).with_name("speed.md"))
    parser.add_argument("--append", action="store_true", help="add this run's section to --out instead of replacing it")
    parser.add_argument(
        "--note",
        default="the machine ran two long training processes and other jobs on its 2 cores: compare ratios, which are "
        "taken within a round",
        help="the machine's conditions during the run, for the report",
    )
    args = parser.parse_args(argv)
    th.set_num_threads(1)
    warnings.filterwarnings("ignore")
    started = time.perf_counter()

    reference, rows, passes = measure(args)

    for row in [reference, *rows]:  # ops and FLOPs, after the timed rounds (counting slows a step down)
        count(row, args)
    env_ms = env_step_ms(args.env)
    # the critics' pass time fitted as a + b * rows over every measurement
    slope = float(np.polyfit([n for n, _ in passes], [ms for _, ms in passes], 1)[0]) if passes else float("nan")

    two_b = 2 * args.batch_size
    ref_train = float(np.median(reference.train)) * 1000
    ordered = [reference, *sorted(rows, key=lambda r: list(ROWS).index(r.key))]
    width = args.critic
    net = f"`net_arch=dict(pi=[256, 256], qf=[{width}, {width}])`"
    command = "python benchmarks/crossq_speed.py " + " ".join(shlex.quote(a) for a in (argv or sys.argv[1:]))
    lines = [
        f"### {args.env}, batch {args.batch_size}, critics {width} wide ({net}), device {args.device}",
        "",
        f"Command: `{command}`",
        "",
        f"- versions: python {platform.python_version()}, torch {th.__version__}, stable-baselines3 "
        f"{stable_baselines3.__version__}, sb3-contrib {sb3_contrib.__version__}, sb3_t4 {sb3_t4.__version__}; "
        f"CPU: {cpu_model()}, {os.cpu_count()} CPU(s), `torch.set_num_threads(1)`",
        f"- protocol: the module docstring; {args.repeats} rounds of `learn({args.steps})` then `train({args.train_steps})`"
        f" per row, after `learning_starts={args.learning_starts}` random steps; K = {args.cap_length}, lambda 0.7; "
        f"{args.note}",
        f"- total wall time: {(time.perf_counter() - started) / 60:.1f} min",
        "",
        "| configuration | train ms/grad step | ratio (grad step) | env ms/step | ratio (env step) | CPU ms/grad step "
        "| CPU ms/env step | joint-pass rows / update | floor (grad step) | trace length | torch ops / grad step "
        "| GFLOP / grad step |",
        "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    floors: dict[str, float] = {}
    ratio: dict[str, float] = {}
    for row in ordered:
        train_ratio = [t / r for t, r in zip(row.train, row.train_ref, strict=True)] if row.train_ref else [1.0]
        learn_ratio = [t / r for t, r in zip(row.learn, row.learn_ref, strict=True)] if row.learn_ref else [1.0]
        ratio[row.key] = float(np.median(train_ratio))
        joint = float(np.mean(row.joint_rows)) if row.joint_rows else float("nan")
        floor = ""
        if row.joint_rows and not row.key.startswith("crossq") and row.key != "sac":  # the multi-step rows
            floors[row.key] = (ref_train + slope * (joint - two_b)) / ref_train
            floor = f"{floors[row.key]:.2f}"
        length = f"{np.mean(row.trace_length):.2f}" if row.trace_length else ""
        lines.append(
            f"| {ROWS[row.key]} | {np.median(row.train) * 1000:.1f} | {quartiles(train_ratio)} "
            f"| {np.median(row.learn) * 1000:.1f} | {quartiles(learn_ratio)} | {np.median(row.train_cpu) * 1000:.1f} "
            f"| {np.median(row.learn_cpu) * 1000:.1f} | {joint:.0f} | {floor} | {length} "
            f"| {row.counts['ops_train']:.0f} | {row.counts['flops_train'] / 1e9:.1f} |"
        )
    small = [ms for n, ms in passes if n == two_b]
    lines += [
        "",
        f"Critics' training-mode forward and backward pass, fitted as a + b * rows over {len(passes)} passes: "
        f"b = {slope:.3f} ms per row; {two_b} rows (CrossQ's pass): {np.median(small) if small else float('nan'):.1f} ms. "
        f"The environment alone: {env_ms:.3f} ms of CPU time per step.",
    ]
    measured = {row.key: row for row in ordered}
    if all(key in measured for key, _ in COMPARISON):
        lines += price_lines(measured, env_ms)
    reading = []
    for c in (1, 8):
        key = f"t4@{c}"
        if key in measured:
            joint = float(np.mean(measured[key].joint_rows))
            reading.append(
                f"CrossQ-T4 at C = {c}: {ratio[key]:.2f}x CrossQ's gradient step (fused Adam in both), floor "
                f"{floors[key]:.2f}, {joint:.0f} joint-pass rows against CrossQ's {two_b}"
            )
    if reading:
        lines += ["", "Reading: " + "; ".join(reading) + "."]
    text = "\n".join(lines)
    write_section(args.out, text, append=args.append)
    print(text)
    return 0


def write_section(path: Path, tables: str, append: bool = False) -> None:
    """``tables`` as the CrossQ section of ``path`` (between :data:`BEGIN` and :data:`END`), or added to it."""
    write_marked_section(path, tables, BEGIN, END, TITLE, append=append)


if __name__ == "__main__":
    sys.exit(main())
