"""
Speed benchmark: SACMultiStep / TD3MultiStep / TQCMultiStep against SB3's SAC / TD3 and sb3-contrib's TQC on one CPU
thread.

What is measured, for every configuration (backbone x operator x batch size):

- **env steps/s** with one gradient step per env step (``train_freq=1``, ``gradient_steps=1``):
  wall time of ``model.learn(steps, reset_num_timesteps=False)`` chunks, after the replay
  buffer was filled once with ``learning_starts`` uniformly random warm-up steps (untimed);
- **train ms/step**: wall time of ``model.train(train_steps, batch_size)`` called directly
  (gradient steps only: no env, no action selection, no storing);
- the mean ``train/trace_length`` (and ``train/trace_coef``, ``train/disagreement``) that the
  multi-step algorithms log, averaged over every update of the timed chunks.

The configurations of one backbone and one batch size are interleaved in rounds: each round
runs SB3's backbone first (with the fused Adam, then with its default Adam), the variants in a
freshly shuffled order, and the two backbone runs again last, so that machine noise hits them
alike. Each ratio is computed inside one round (time per step of the variant / the mean of the
two bracketing runs of its reference, all at the same batch size, seconds apart); the median (and
quartiles) over rounds is reported.

Usage (the command that produced ``speed.md``)::

    python benchmarks/speed.py --env Hopper-v5 --steps 60 --train-steps 30 --repeats 20 \
        --batch-sizes 100 256 --algos sac td3 --profile --out benchmarks/speed.md

``--algos tqc`` (sb3-contrib installed) measures TQCMultiStep against sb3-contrib's TQC the same way.
"""

from __future__ import annotations

import argparse
import contextlib
import csv
import functools
import io
import os
import platform
import random
import shlex
import sys
import time
import warnings
from collections.abc import Iterator
from dataclasses import dataclass, field
from typing import Any

import gymnasium as gym
import numpy as np
import stable_baselines3
import torch as th
from stable_baselines3 import SAC, TD3
from stable_baselines3.common.base_class import BaseAlgorithm
from stable_baselines3.common.logger import Logger
from stable_baselines3.common.noise import NormalActionNoise

import sb3_t4
from sb3_t4 import SACMultiStep, TD3MultiStep
from sb3_t4.reporting import cpu_model

OPERATOR_NAMES = ("one_step", "nstep", "pql", "retrace", "t4")
#: Goals: maximum ratio (time per env step / SB3 backbone's with the same fused Adam), by backbone, row and batch size.
_BOOKKEEPING = {"one_step": {100: 1.03, 256: 1.03}, "nstep": {100: 1.05, 256: 1.05}}
_CORRECTED = {"sac": {100: 1.45, 256: 1.7}, "td3": {100: 1.6, 256: 1.9}}  # retrace, t4 and t4 with the coupling proxy
GOALS: dict[str, dict[str, dict[int, float]]] = {
    algo: {**_BOOKKEEPING, **dict.fromkeys(("retrace", "t4", "t4_coupling"), goals)} for algo, goals in _CORRECTED.items()
}
GOALS["sac"]["pql"] = {100: 1.3, 256: 1.7}
#: Goals for the default against default ratio (our class with its defaults / SB3's class with its defaults), batch 100.
DEFAULT_GOALS = {"sac": {"t4": 1.15}, "td3": {"t4": 1.35}}
#: Row labels: the reference class of each backbone and the multi-step class's name.
REFERENCE = {"sac": "SB3 SAC", "td3": "SB3 TD3", "tqc": "sb3-contrib TQC"}
MULTISTEP = {"sac": "SACMultiStep", "td3": "TD3MultiStep", "tqc": "TQCMultiStep"}
#: Goal for the non-train time per env step (acting, log beta, storing): at most this many ms above SB3's.
NON_TRAIN_GOAL_MS = 0.1
FUSED = dict(optimizer_kwargs=dict(fused=True))
TRACE_KEYS = ("train/trace_length", "train/trace_coef", "train/disagreement")


class CaptureLogger(Logger):
    """An SB3 logger without outputs that keeps every value of the trace statistics it is given."""

    def __init__(self) -> None:
        super().__init__(folder=None, output_formats=[])
        self.captured: dict[str, list[float]] = {key: [] for key in TRACE_KEYS}
        self.capturing = False

    def record(self, key: str, value: Any, exclude: str | tuple[str, ...] | None = None) -> None:
        if self.capturing and key in self.captured:
            self.captured[key].append(float(value))
        super().record(key, value, exclude)


@dataclass
class Config:
    algo: str  # "sac" or "td3"
    name: str  # row label, e.g. "SB3 SAC", "SACMultiStep t4"
    key: str  # "base" (SB3, fused Adam), "base_default" (SB3, its default Adam), "sb3_nstep5", or the operator name
    batch_size: int
    model: BaseAlgorithm | None = None
    logger: CaptureLogger | None = None
    learn_s_per_step: list[float] = field(default_factory=list)
    train_s_per_step: list[float] = field(default_factory=list)
    collect_s_per_step: list[float] = field(default_factory=list)  # learn() with gradient_steps=0: no train() call
    # the SB3 backbone's time per step in the same round: mean of the two runs that bracket it
    learn_ref: list[float] = field(default_factory=list)
    train_ref: list[float] = field(default_factory=list)
    collect_ref: list[float] = field(default_factory=list)
    # SB3's backbone with its default Adam in the same round (default against default)
    default_ref: list[float] = field(default_factory=list)


def make_model(algo: str, key: str, env_id: str, batch_size: int, args: argparse.Namespace) -> BaseAlgorithm:
    env = gym.make(env_id)
    common: dict[str, Any] = dict(
        learning_starts=args.learning_starts,
        batch_size=batch_size,
        buffer_size=args.buffer_size,
        train_freq=1,
        gradient_steps=1,
        policy_kwargs=dict(net_arch=[256, 256]),
        seed=args.seed,
        device="cpu",
        verbose=0,
    )
    if algo == "td3":
        n_actions = int(np.prod(env.action_space.shape))  # type: ignore[arg-type]
        common["action_noise"] = NormalActionNoise(np.zeros(n_actions), args.td3_noise * np.ones(n_actions))
    backbone, multistep = backbone_classes(algo)
    if key == "base_default":
        return backbone("MlpPolicy", env, **common)
    fused = dict(common, policy_kwargs=dict(common["policy_kwargs"], **FUSED))
    if key == "base":
        return backbone("MlpPolicy", env, **fused)
    if key == "sb3_nstep5":
        return backbone("MlpPolicy", env, n_steps=args.cap_length, **fused)
    operator, options = ("t4", {"disagreement": "coupling"}) if key == "t4_coupling" else (key, {})
    return multistep(
        "MlpPolicy",
        env,
        operator=operator,
        cap_length=args.cap_length,
        lambda_=args.lambda_,
        operator_kwargs=options,
        **common,
    )


def backbone_classes(algo: str) -> tuple[type[BaseAlgorithm], type[BaseAlgorithm]]:
    """The reference class of a backbone and its multi-step class."""
    if algo == "tqc":
        from sb3_contrib import TQC

        from sb3_t4 import TQCMultiStep

        return TQC, TQCMultiStep
    return (SAC, SACMultiStep) if algo == "sac" else (TD3, TD3MultiStep)


def build_configs(args: argparse.Namespace) -> list[Config]:
    configs = []
    for algo in args.algos:
        reference, multistep = REFERENCE[algo], MULTISTEP[algo]
        keys = [
            ("base", f"{reference} (fused Adam)"),
            ("base_default", f"{reference} (default Adam)"),
            ("sb3_nstep5", f"{reference} n_steps={args.cap_length} (fused Adam)"),
            *[(op, f"{multistep} {op}") for op in OPERATOR_NAMES],
            ("t4_coupling", f"{multistep} t4 (coupling)"),
        ]
        for batch_size in args.batch_sizes:
            for key, name in keys:
                configs.append(Config(algo, name, key, batch_size))
    return configs


def learn_and_train_seconds(model: BaseAlgorithm, steps: int, train_steps: int, batch_size: int) -> tuple[float, float]:
    """Wall seconds per env step of ``learn(steps)`` (collection and its gradient steps) and per gradient step of a
    direct ``train(train_steps, batch_size)``, the model going on from where it was."""
    start = time.perf_counter()
    model.learn(steps, reset_num_timesteps=False)
    learn = (time.perf_counter() - start) / steps
    start = time.perf_counter()
    model.train(gradient_steps=train_steps, batch_size=batch_size)  # type: ignore[attr-defined]
    return learn, (time.perf_counter() - start) / train_steps


def timed_round(config: Config, args: argparse.Namespace) -> None:
    model, logger = config.model, config.logger
    assert model is not None and logger is not None
    logger.capturing = True
    learn, train = learn_and_train_seconds(model, args.steps, args.train_steps, config.batch_size)
    config.learn_s_per_step.append(learn)
    config.train_s_per_step.append(train)
    logger.capturing = False
    # acting, log beta, env stepping, storing and logging alone: SB3's learn() skips train() with gradient_steps=0
    gradient_steps, model.gradient_steps = model.gradient_steps, 0  # type: ignore[attr-defined]
    start = time.perf_counter()
    model.learn(args.steps, reset_num_timesteps=False)
    config.collect_s_per_step.append((time.perf_counter() - start) / args.steps)
    model.gradient_steps = gradient_steps  # type: ignore[attr-defined]


def paired_ratio(values: list[float], reference: list[float]) -> tuple[float, float, float]:
    """Median and quartiles over rounds of variant / reference, both measured in the same round."""
    if not reference:  # the backbone itself
        return 1.0, 1.0, 1.0
    times = np.asarray(values)
    if len(times) == 2 * len(reference):  # the bracketing backbone runs twice a round: its mean per round
        times = times.reshape(-1, 2).mean(axis=1)
    ratios = times / np.asarray(reference)
    q25, median, q75 = np.percentile(ratios, [25, 50, 75])
    return float(median), float(q25), float(q75)


def paired_difference(values: list[float], reference: list[float]) -> float:
    """Median over rounds of variant - reference, both measured in the same round (0 for the backbone itself)."""
    if not reference:
        return 0.0
    times = np.asarray(values)
    if len(times) == 2 * len(reference):
        times = times.reshape(-1, 2).mean(axis=1)
    return float(np.median(times - np.asarray(reference)))


# ------------------------------------------------------------------------------ profiling


class Timers:
    """
    Wall-clock accumulators around methods (one perf_counter pair per call). A call made
    inside another wrapped call is recorded under ``"outer > inner"``, and every wrapped
    call's own time excluding its wrapped children under ``"outer (self)"``.
    """

    def __init__(self) -> None:
        self.total: dict[str, float] = {}
        self.children: dict[str, float] = {}
        self.rows: dict[str, int] = {}  # rows (first dimension of the first tensor argument) passed to each path
        self._stack: list[str] = []
        self._restore: list[tuple[Any, str, Any]] = []

    def add(self, label: str, seconds: float) -> None:
        self.total[label] = self.total.get(label, 0.0) + seconds

    def wrap(self, obj: Any, attr: str, label: str) -> None:
        if obj is None or not hasattr(obj, attr):
            return
        original = getattr(obj, attr)
        had_own = hasattr(obj, "__dict__") and attr in vars(obj)

        @functools.wraps(original)
        def timed(*a: Any, **k: Any) -> Any:
            path = f"{self._stack[-1]} > {label}" if self._stack else label
            first = a[0] if a else None
            if isinstance(first, th.Tensor) and first.dim() > 0:
                self.rows[path] = self.rows.get(path, 0) + int(first.shape[0])
            self._stack.append(path)
            start = time.perf_counter()
            try:
                return original(*a, **k)
            finally:
                seconds = time.perf_counter() - start
                self._stack.pop()
                self.add(path, seconds)
                if self._stack:
                    self.children[self._stack[-1]] = self.children.get(self._stack[-1], 0.0) + seconds

        setattr(obj, attr, timed)
        self._restore.append((obj, attr, original if had_own else None))

    def unwrap(self) -> None:
        for obj, attr, original in reversed(self._restore):
            if original is None:
                delattr(obj, attr)
            else:
                setattr(obj, attr, original)
        self._restore.clear()

    def per_step(self, steps: int) -> dict[str, float]:
        """ms per gradient step for each path, plus ``(self)`` rows for paths with wrapped children."""
        out = {k: v / steps * 1000 for k, v in self.total.items()}
        for parent, child_seconds in self.children.items():
            out[f"{parent} (self)"] = (self.total[parent] - child_seconds) / steps * 1000
        return out


@contextlib.contextmanager
def timed_backward(timers: Timers) -> Iterator[None]:
    """Time every ``Tensor.backward`` call (the backward passes of all losses)."""
    original = th.Tensor.backward

    def backward(self: th.Tensor, *a: Any, **k: Any) -> Any:
        start = time.perf_counter()
        try:
            return original(self, *a, **k)
        finally:
            timers.add("backward (all losses)", time.perf_counter() - start)

    th.Tensor.backward = backward  # type: ignore[method-assign]
    try:
        yield
    finally:
        th.Tensor.backward = original  # type: ignore[method-assign]


def instrument(model: BaseAlgorithm, timers: Timers) -> None:
    policy: Any = model.policy
    timers.wrap(model.replay_buffer, "sample", "buffer.sample")
    timers.wrap(policy.actor, "action_log_prob", "actor.action_log_prob")  # SAC: a ~ pi and log pi
    timers.wrap(policy.actor, "get_action_dist_params", "actor.get_action_dist_params")  # SAC: actor MLP pass
    timers.wrap(policy.actor, "forward", "actor.forward")  # TD3: actor MLP pass (actor loss)
    timers.wrap(getattr(policy, "actor_target", None), "forward", "actor_target.forward")  # TD3
    timers.wrap(policy.critic, "forward", "critic.forward")
    timers.wrap(policy.critic, "q1_forward", "critic.q1_forward")
    timers.wrap(policy.critic_target, "forward", "critic_target.forward")
    for optimizer in (policy.actor.optimizer, policy.critic.optimizer, getattr(model, "ent_coef_optimizer", None)):
        timers.wrap(optimizer, "step", "optimizer.step")
        timers.wrap(optimizer, "zero_grad", "optimizer.zero_grad")
    timers.wrap(model, "_multistep_target", "_multistep_target")
    timers.wrap(model, "_target_policy", "_target_policy")
    timers.wrap(model, "_target_values", "_target_values")
    timers.wrap(model, "_accumulate_trace_stats", "_accumulate_trace_stats")
    operator = getattr(model, "trace_operator", None)
    timers.wrap(operator, "traces", "operator.traces")
    timers.wrap(operator, "returns", "operator.returns")
    timers.wrap(operator, "returns_from_last", "operator.returns_from_last")


def op_count(model: BaseAlgorithm, batch_size: int, steps: int) -> float:
    """Top-level torch (aten) ops per gradient step of ``model.train`` (an op called inside another is not counted)."""
    from torch.profiler import ProfilerActivity, profile

    steps = min(steps, 20)
    with profile(activities=[ProfilerActivity.CPU]) as prof:
        model.train(gradient_steps=steps, batch_size=batch_size)  # type: ignore[attr-defined]
    top = [
        e
        for e in prof.events()
        if e.name.startswith("aten::") and (e.cpu_parent is None or not e.cpu_parent.name.startswith("aten::"))
    ]
    return len(top) / steps


#: The target-network passes of the multi-step targets (profile paths), by backbone.
TARGET_PASSES = {
    "sac": {
        "critic": "_multistep_target > critic_target.forward",
        "actor": "_multistep_target > actor.get_action_dist_params",
    },
    "td3": {"critic": "_multistep_target > critic_target.forward", "actor": "_multistep_target > actor_target.forward"},
}
TARGET_PASSES["tqc"] = TARGET_PASSES["sac"]  # the same actor; the critic pass is that of the quantile critics


def network_floor(
    algo: str,
    batch_size: int,
    results: list[tuple[str, dict[str, float]]],
    rows_per_segment: list[tuple[str, dict[str, float]]],
    keys: dict[str, str],
) -> list[str]:
    """
    A floor under each row's gradient-step ratio from its target-network work alone: the time of each target
    network's pass is fitted as ``a + b * rows`` over the multi-step rows (least squares), and the floor is SB3's
    train time plus ``b`` times the rows the row puts through that network beyond SB3's one per segment, over SB3's
    train time (book-keeping free, network passes as measured).
    """
    times = dict(results)
    rows = dict(rows_per_segment)
    base_name = next(name for name, _ in results if keys[name] == "base")
    multistep = [name for name, _ in results if not keys[name].startswith("base")]
    slopes = {}
    for network, path in TARGET_PASSES[algo].items():
        points = [(rows[n][path] * batch_size, times[n][path]) for n in multistep if path in rows[n] and path in times[n]]
        if len({x for x, _ in points}) < 2:
            return []
        slopes[network] = float(np.polyfit([x for x, _ in points], [y for _, y in points], 1)[0])  # ms per row
    base = times[base_name]["train (wall)"]
    lines = [
        f"Network floor, {algo.upper()} batch {batch_size}: each target pass fitted as a + b x rows over the multi-step "
        f"rows (b = {1000 * slopes['critic']:.2f} us per row for the twin target critic, "
        f"{1000 * slopes['actor']:.2f} us for the target {'actor' if algo == 'sac' else 'actor (TD3)'}); floor = "
        "(SB3's train time + b x the rows beyond SB3's one per segment) / SB3's train time: the gradient-step ratio "
        "a row would have if everything but its target-network work were free.",
        "",
        "| configuration | critic rows / segment | actor rows / segment | floor (grad step) | measured (profile) | goal |",
        "|---|---:|---:|---:|---:|---:|",
    ]
    for name in multistep:
        critic = rows[name].get(TARGET_PASSES[algo]["critic"], 0.0)
        actor = rows[name].get(TARGET_PASSES[algo]["actor"], 0.0)
        extra = slopes["critic"] * max(critic - 1.0, 0.0) * batch_size + slopes["actor"] * max(actor - 1.0, 0.0) * batch_size
        goal = GOALS.get(algo, {}).get(keys[name], {}).get(batch_size)
        lines.append(
            f"| {name} | {critic:.2f} | {actor:.2f} | {(base + extra) / base:.2f} | "
            f"{times[name]['train (wall)'] / base:.2f} | {'' if goal is None else goal} |"
        )
    lines.append("")
    return lines


def profile_models(configs: list[Config], args: argparse.Namespace) -> str:
    """Where the time of one gradient step goes: method timers and the top torch ops."""
    lines = ["## Profile: where the time of one gradient step goes", ""]
    lines.append(
        f"After the timed runs, `model.train({args.profile_steps}, batch_size)` is called on each model with its "
        "methods wrapped by wall-clock timers (ms per gradient step). `a > b` is time in `b` called from `a`; "
        "`a (self)` is `a`'s time outside the wrapped calls it makes: for `_multistep_target` that is the tensor "
        "book-keeping around the network passes (gathering flat rows, putting values back into [B, K], the "
        "log-probabilities of the stored actions, sampling a~ and its log-probability; in 0.2.0 partly inside "
        "`_target_policy` and `_target_values`). *train (other)* is the rest of `train()` "
        "(losses, polyak updates, `.item()`). The models are measured one after the other, so compare rows "
        "within a column more than across columns."
    )
    lines.append("")
    targets = [c for c in configs if c.key in ("base", "nstep", "pql", "retrace", "t4", "t4_coupling")]
    for algo in args.algos:
        for batch_size in args.batch_sizes:
            group = [c for c in targets if c.batch_size == batch_size and c.algo == algo]
            if not group:
                continue
            results = []
            rows_per_segment: list[tuple[str, dict[str, float]]] = []
            for config in group:
                model = config.model
                assert model is not None
                model.train(gradient_steps=10, batch_size=batch_size)  # warm
                timers = Timers()
                instrument(model, timers)
                with timed_backward(timers):
                    start = time.perf_counter()
                    model.train(gradient_steps=args.profile_steps, batch_size=batch_size)
                    wall = time.perf_counter() - start
                timers.unwrap()
                per = timers.per_step(args.profile_steps)
                per["train (wall)"] = wall / args.profile_steps * 1000
                top_level = sum(
                    v for k, v in per.items() if " > " not in k and not k.endswith("(self)") and k != "train (wall)"
                )
                per["train (other)"] = per["train (wall)"] - top_level
                results.append((config.name, per))
                network_rows = {
                    k: v / args.profile_steps / batch_size
                    for k, v in timers.rows.items()
                    if k.endswith(("forward", "get_action_dist_params", "action_log_prob"))
                }
                network_rows["torch ops per gradient step"] = op_count(model, batch_size, args.profile_steps)
                rows_per_segment.append((config.name, network_rows))
            keys: list[str] = []
            for _, per in results:
                keys += [k for k in per if k not in keys]
            order = ["train (wall)", *sorted(k for k in keys if k != "train (wall)")]
            lines.append(f"### {algo.upper()}, batch {batch_size} (ms per gradient step)")
            lines.append("")
            lines.append("| section | " + " | ".join(name for name, _ in results) + " |")
            lines.append("|---|" + "---:|" * len(results))
            for k in order:
                lines.append(f"| {k} | " + " | ".join(f"{per[k]:.3f}" if k in per else "" for _, per in results) + " |")
            lines.append("")
            lines.append(
                f"Work per gradient step, {algo.upper()} batch {batch_size}: network rows per sampled segment "
                "(rows of the first argument of each network call, divided by the batch size: SB3 puts 1 row per "
                "segment through each target network, a multi-step target up to K, or 2K - 1 for the critic of "
                "Retrace and T4) and the number of top-level torch ops of one `train(1)` step (torch.profiler; "
                "each costs a few microseconds of dispatch on a CPU, whatever its size)."
            )
            lines.append("")
            row_keys: list[str] = []
            for _, counts in rows_per_segment:
                row_keys += [k for k in counts if k not in row_keys]
            lines.append("| network call | " + " | ".join(name for name, _ in rows_per_segment) + " |")
            lines.append("|---|" + "---:|" * len(rows_per_segment))
            for k in sorted(row_keys, key=lambda k: (k.startswith("torch"), k)):
                spec = ".0f" if k.startswith("torch") else ".2f"
                lines.append(
                    f"| {k} | " + " | ".join(format(c[k], spec) if k in c else "" for _, c in rows_per_segment) + " |"
                )
            lines.append("")
            lines += network_floor(algo, batch_size, results, rows_per_segment, {c.name: c.key for c in group})

    # torch op-level view of SACMultiStep t4 and SB3 SAC at the smallest batch
    from torch.profiler import ProfilerActivity, profile

    for config in configs:
        if config.algo != args.algos[0] or config.batch_size != min(args.batch_sizes) or config.key not in ("base", "t4"):
            continue
        model = config.model
        assert model is not None
        with profile(activities=[ProfilerActivity.CPU]) as prof:
            model.train(gradient_steps=args.profile_steps, batch_size=config.batch_size)
        events = sorted(prof.key_averages(), key=lambda e: e.self_cpu_time_total, reverse=True)[:15]
        total = sum(e.self_cpu_time_total for e in prof.key_averages())
        lines.append(
            f"### torch.profiler, {config.name}, batch {config.batch_size}: top ops by self CPU time "
            f"(profiler overhead inflates small ops; total {total / args.profile_steps / 1000:.2f} ms/step under the profiler)"
        )
        lines.append("")
        lines.append("| op | self ms/step | share | calls/step |")
        lines.append("|---|---:|---:|---:|")
        for e in events:
            lines.append(
                f"| `{e.key}` | {e.self_cpu_time_total / args.profile_steps / 1000:.3f} | "
                f"{100 * e.self_cpu_time_total / total:.1f}% | {e.count / args.profile_steps:.1f} |"
            )
        lines.append("")
    return "\n".join(lines)


# ------------------------------------------------------------------------------ report


def header_lines(args: argparse.Namespace, command: str, elapsed: float) -> list[str]:
    """The report's title, command, versions, hardware and the protocol of the measurement."""
    references = " / ".join(f"{'sb3-contrib' if algo == 'tqc' else 'SB3'}'s {algo.upper()}" for algo in args.algos)
    contrib = ""
    if "tqc" in args.algos:
        import sb3_contrib

        contrib = f", sb3-contrib {sb3_contrib.__version__}"
    return [
        f"# Speed: multi-step {' / '.join(algo.upper() for algo in args.algos)} against {references}",
        "",
        f"Command: `{command}`",
        "",
        f"- versions: python {platform.python_version()}, torch {th.__version__}, stable-baselines3 "
        f"{stable_baselines3.__version__}{contrib}, gymnasium {gym.__version__}, sb3_t4 {sb3_t4.__version__}",
        f"- CPU: {cpu_model()}, {os.cpu_count()} CPU(s); "
        f"`torch.set_num_threads({args.threads})` (torch reports {th.get_num_threads()} thread(s)); "
        "device cpu; a virtual machine on a shared host, whose speed drifts within a run (the quartiles below show "
        "how much), so absolute speeds are noisy: read the ratios, each computed within one round",
        f"- env {args.env}; one gradient step per env step (`train_freq=1`, `gradient_steps=1`); "
        "`net_arch=[256, 256]` for actor and critics of every row (SB3's default MLP for SAC; SB3's TD3 default is "
        "[400, 300], replaced by [256, 256] so that both backbones match the paper's networks); "
        f"K = `cap_length` = {args.cap_length}, `lambda_` = {args.lambda_}; TD3 (all TD3 rows) with "
        f"`NormalActionNoise(0, {args.td3_noise})`; SB3's (sb3-contrib's for TQC) defaults otherwise (SAC lr 3e-4, "
        "automatic entropy; TD3 lr 1e-3, policy_delay 2; TQC lr 3e-4, automatic entropy, 2 critics of 25 quantiles, "
        f"2 dropped per critic; gamma 0.99, tau 0.005), `buffer_size={args.buffer_size}`, seed {args.seed}",
        f"- protocol: each model first collects `learning_starts={args.learning_starts}` uniformly random steps "
        f"(untimed), then per repeat `learn({args.steps}, reset_num_timesteps=False)` is timed (env steps/s, includes "
        f"acting, env stepping, storing, and for the multi-step classes computing log beta of every action) and then "
        f"`train({args.train_steps}, batch_size)` called directly (gradient steps only), then `learn({args.steps})` "
        "again with `gradient_steps=0` (collection only: SB3's `learn()` then never calls `train()`); "
        f"{args.repeats} rounds per "
        "backbone and batch size; a round runs SB3's backbone first (fused Adam, then default Adam), the other "
        "configurations in a freshly shuffled order, and the two backbone runs again last; each ratio is the row's time "
        "per step over the mean of the two bracketing runs of its reference in the same round; speeds are medians over all "
        "timed chunks, ratios are medians over rounds "
        "(quartiles of the within-round ratios in brackets)",
        "- optimizers: every SB3 row named *fused Adam* gets `optimizer_kwargs=dict(fused=True)` through "
        "`policy_kwargs`; the multi-step rows use their default, which is the same fused Adam (torch's fused "
        "implementation of the same update); *SB3 (default Adam)* is SB3 as a user gets it (torch's default Adam)",
        "- ratio (same optimizer) = time per step of the row / time per step of the reference (SB3's SAC or TD3, "
        "sb3-contrib's TQC) with the fused Adam at "
        "the same batch size (a slowdown: 1.5 means 1.5x the time, i.e. 1/1.5 of the steps/s); ratio (default vs "
        "default) = time per env step of the row / that of SB3's class with its own defaults (the mean of its two "
        "bracketing runs) in the same round",
        "- goals: one_step <= 1.03 and nstep <= 1.05 (SAC and TD3, both sizes); SAC pql <= 1.3, retrace and t4 <= 1.45 "
        "at batch 100 and <= 1.7 at 256; TD3 retrace and t4 <= 1.6 at batch 100 and <= 1.9 at 256 (t4 coupling held "
        "to t4's goal; no goal for TD3 pql, nor for TQC); default against default at batch 100: SACMultiStep t4 <= 1.15, "
        'TD3MultiStep t4 <= 1.35; non-train time per env step at most 0.1 ms above SB3\'s (fused) row. "goal met" is '
        "given for the env-steps ratio and for the gradient-step ratio",
        "- non-train ms/env step: median time per env step of the collection-only chunks (acting, log beta, env "
        "stepping, storing, logging); *over SB3*: the median over rounds of the row's collection time per step minus "
        "that of the bracketing SB3 (fused Adam) runs of the same round",
        "- trace length: mean of `train/trace_length` logged by the algorithm over every update of the timed runs "
        "(coef: `train/trace_coef`, p: `train/disagreement`, T4 only)",
        f"- total wall time of the run: {elapsed / 60:.1f} min",
        *([f"- {args.note}"] if args.note else []),
        "",
    ]


def write_report(configs: list[Config], args: argparse.Namespace, command: str, elapsed: float, profile_md: str) -> None:
    rows = []
    for config in configs:
        logger = config.logger
        assert logger is not None
        trace = {k: (float(np.mean(v)) if v else None) for k, v in logger.captured.items()}
        learn_ratio, learn_q25, learn_q75 = paired_ratio(config.learn_s_per_step, config.learn_ref)
        train_ratio, train_q25, train_q75 = paired_ratio(config.train_s_per_step, config.train_ref)
        goal = GOALS.get(config.algo, {}).get(config.key, {}).get(config.batch_size)
        default_ratio, default_q25, default_q75 = paired_ratio(config.learn_s_per_step, config.default_ref)
        default_goal = DEFAULT_GOALS.get(config.algo, {}).get(config.key) if config.batch_size == 100 else None
        non_train = float(np.median(config.collect_s_per_step))
        over_sb3 = paired_difference(config.collect_s_per_step, config.collect_ref)
        rows.append(
            dict(
                algo=config.algo,
                batch_size=config.batch_size,
                config=config.name,
                key=config.key,
                env_steps_per_s=1.0 / float(np.median(config.learn_s_per_step)),
                ratio_env_step_time=learn_ratio,
                ratio_env_step_time_q25=learn_q25,
                ratio_env_step_time_q75=learn_q75,
                train_ms_per_grad_step=1000 * float(np.median(config.train_s_per_step)),
                ratio_grad_step_time=train_ratio,
                ratio_grad_step_time_q25=train_q25,
                ratio_grad_step_time_q75=train_q75,
                non_train_ms_per_env_step=1000 * non_train,
                non_train_ms_over_sb3=1000 * over_sb3,
                non_train_goal_met=None if not config.key.startswith(OPERATOR_NAMES) else 1000 * over_sb3 <= NON_TRAIN_GOAL_MS,
                goal=goal,
                goal_met_env_steps=None if goal is None else learn_ratio <= goal,
                goal_met_grad_steps=None if goal is None else train_ratio <= goal,
                ratio_default_vs_default=default_ratio,
                ratio_default_vs_default_q25=default_q25,
                ratio_default_vs_default_q75=default_q75,
                default_goal=default_goal,
                default_goal_met=None if default_goal is None else default_ratio <= default_goal,
                trace_length=trace["train/trace_length"],
                trace_coef=trace["train/trace_coef"],
                disagreement=trace["train/disagreement"],
                timed_chunks=len(config.learn_s_per_step),
            )
        )

    csv_path = args.out.rsplit(".", 1)[0] + ".csv"
    with open(csv_path, "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)

    def fmt(x: float | None, spec: str = ".2f") -> str:
        return "" if x is None else format(x, spec)

    def yes_no(x: bool | None) -> str:
        return "" if x is None else ("yes" if x else "**no**")

    md = header_lines(args, command, elapsed)
    for algo in args.algos:
        for batch_size in args.batch_sizes:
            group = [r for r in rows if r["algo"] == algo and r["batch_size"] == batch_size]
            md.append(f"## {algo.upper()}, batch size {batch_size}")
            md.append("")
            md.append(
                "| configuration | env steps/s | ratio (env step time) | train ms/grad step | ratio (grad step time) | "
                "goal | goal met (env steps) | goal met (grad steps) | default vs default | goal | goal met | "
                "non-train ms/env step | over SB3 (ms) | goal met | trace length | trace coef | p |"
            )
            md.append("|---|---:|---:|---:|---:|---:|:---:|:---:|---:|---:|:---:|---:|---:|:---:|---:|---:|---:|")
            for r in group:
                md.append(
                    f"| {r['config']} | {r['env_steps_per_s']:.1f} | {r['ratio_env_step_time']:.2f} "
                    f"({r['ratio_env_step_time_q25']:.2f}-{r['ratio_env_step_time_q75']:.2f}) | "
                    f"{r['train_ms_per_grad_step']:.2f} | {r['ratio_grad_step_time']:.2f} "
                    f"({r['ratio_grad_step_time_q25']:.2f}-{r['ratio_grad_step_time_q75']:.2f}) | "
                    f"{fmt(r['goal'])} | {yes_no(r['goal_met_env_steps'])} | {yes_no(r['goal_met_grad_steps'])} | "
                    f"{r['ratio_default_vs_default']:.2f} | {fmt(r['default_goal'])} | {yes_no(r['default_goal_met'])} | "
                    f"{r['non_train_ms_per_env_step']:.2f} | {r['non_train_ms_over_sb3']:+.2f} | "
                    f"{yes_no(r['non_train_goal_met'])} | {fmt(r['trace_length'])} | {fmt(r['trace_coef'])} | "
                    f"{fmt(r['disagreement'])} |"
                )
            md.append("")
    md.append(f"CSV beside this file: `{csv_path.rsplit('/', 1)[-1]}`.")
    md.append("")
    if profile_md:
        md.append(profile_md)
        md.append("")
    # the sections that chunk_speed.py (sequence sampling), crossq_speed.py and step_ops.py write into it are kept
    if os.path.exists(args.out):
        with open(args.out) as f:
            previous = f.read()
        for name in ("chunk_speed", "crossq_speed", "step_ops"):
            begin, end = f"<!-- {name}: begin -->", f"<!-- {name}: end -->"
            if begin in previous and end in previous:
                md += [previous[previous.index(begin) : previous.index(end) + len(end)], ""]
    with open(args.out, "w") as f:
        f.write("\n".join(md))


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0] if __doc__ else None)
    parser.add_argument("--env", default="Hopper-v5")
    parser.add_argument("--steps", type=int, default=60, help="env steps per timed learn() chunk")
    parser.add_argument("--train-steps", type=int, default=30, help="gradient steps per timed direct train() call")
    parser.add_argument("--repeats", type=int, default=20, help="rounds per backbone and batch size")
    parser.add_argument("--batch-sizes", type=int, nargs="+", default=[100, 256])
    parser.add_argument("--algos", nargs="+", choices=["sac", "td3", "tqc"], default=["sac", "td3"])
    parser.add_argument("--learning-starts", type=int, default=2000)
    parser.add_argument("--buffer-size", type=int, default=100_000)
    parser.add_argument("--cap-length", type=int, default=5)
    parser.add_argument("--lambda", dest="lambda_", type=float, default=0.7)
    parser.add_argument("--td3-noise", type=float, default=0.1)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--profile", action="store_true", help="append a profile of one gradient step")
    parser.add_argument("--profile-steps", type=int, default=100)
    parser.add_argument("--out", default="benchmarks/speed.md")
    parser.add_argument("--note", default="", help="a line on the conditions of the run, added to the report's header")
    args = parser.parse_args(argv)
    command = "python " + shlex.join([sys.argv[0], *(argv if argv is not None else sys.argv[1:])])

    th.set_num_threads(args.threads)
    warnings.filterwarnings("ignore")
    started = time.perf_counter()
    configs = build_configs(args)
    for config in configs:
        config.model = make_model(config.algo, config.key, args.env, config.batch_size, args)
        config.logger = CaptureLogger()
        config.model.set_logger(config.logger)
        config.model.learn(args.learning_starts)  # warm-up: uniform random actions, no gradient step
        # one untimed chunk so that lazy initialisations do not land in the first timed repeat
        config.model.learn(max(50, args.steps), reset_num_timesteps=False)
    print(f"set-up done in {time.perf_counter() - started:.0f} s", flush=True)

    rng = random.Random(args.seed)
    groups = [(algo, bs) for bs in args.batch_sizes for algo in args.algos]
    for round_ in range(args.repeats):
        for algo, batch_size in groups:
            group = [c for c in configs if c.algo == algo and c.batch_size == batch_size]
            base = next(c for c in group if c.key == "base")
            default = next(c for c in group if c.key == "base_default")
            others = [c for c in group if c not in (base, default)]
            rng.shuffle(others)
            # the backbone brackets the round, with the fused Adam (the reference of the same-optimizer ratios) and
            # with its default Adam (the reference of default against default): each runs first and last, the
            # others in a fresh random order between them
            for config in [base, default, *others, default, base]:
                timed_round(config, args)
            learn_ref, train_ref = float(np.mean(base.learn_s_per_step[-2:])), float(np.mean(base.train_s_per_step[-2:]))
            collect_ref = float(np.mean(base.collect_s_per_step[-2:]))
            default_ref = float(np.mean(default.learn_s_per_step[-2:]))
            for config in [default, *others]:
                config.learn_ref.append(learn_ref)
                config.train_ref.append(train_ref)
                config.collect_ref.append(collect_ref)
            for config in group:
                config.default_ref.append(default_ref)
            ordered = sorted([default, *others], key=lambda c: c.key)
            summary = ", ".join(f"{c.key} {c.learn_s_per_step[-1] / learn_ref:.2f}" for c in ordered)
            print(f"round {round_} {algo} B={batch_size} ({time.perf_counter() - started:.0f} s): {summary}", flush=True)
    profile_md = ""
    if args.profile:
        buffer = io.StringIO()
        with contextlib.redirect_stdout(buffer):
            profile_md = profile_models(configs, args)
    elapsed = time.perf_counter() - started
    write_report(configs, args, command, elapsed, profile_md)
    print(f"wrote {args.out} in {elapsed / 60:.1f} min", flush=True)


if __name__ == "__main__":
    main()
