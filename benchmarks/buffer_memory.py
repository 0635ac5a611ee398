"""
Memory of :class:`sb3_t4.SequenceReplayBuffer` against SB3's ``ReplayBuffer`` at Hopper-v5 sizes.

Requirement: at 1M capacity with Hopper-v5 spaces (observation 11, action 3), the sequence buffer
uses within 5% of SB3's ``ReplayBuffer`` plus one float32 log-probability column.

Two measurements, for the default layout and for ``optimize_memory_usage=True``:

- ``nbytes`` of every array of both buffers (built in this process; ``np.zeros`` does not touch
  the pages, so this is cheap);
- the resident set size (RSS, ``/proc/self/status``) growth after building and filling each buffer
  with ones (every page touched), each in its own fresh subprocess.

Run from the repository root::

    python benchmarks/buffer_memory.py

It writes ``benchmarks/buffer_memory.md`` (``--out`` to change) and prints the same table.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np

from sb3_t4 import reporting

HOPPER_OBS_SHAPE = (11,)
HOPPER_ACT_SHAPE = (3,)
LOG_PROB_DTYPE = np.float32  # the behaviour log-probability column of the requirement
VARIANTS = {
    "default": {"optimize_memory_usage": False, "handle_timeout_termination": True},
    "optimize_memory_usage": {"optimize_memory_usage": True, "handle_timeout_termination": False},
}


def hopper_obs_dtype() -> tuple[np.dtype, str]:
    """The dtype gymnasium gives Hopper-v5 observations (float64), and where that came from."""
    try:
        import gymnasium as gym

        env = gym.make("Hopper-v5")
        space = env.observation_space
        action_space = env.action_space
        env.close()
        assert space.shape == HOPPER_OBS_SHAPE and action_space.shape == HOPPER_ACT_SHAPE, (space, action_space)
        return np.dtype(space.dtype), f"gymnasium.make('Hopper-v5'): observation {space}, action {action_space}"
    except Exception as exc:  # mujoco not installed: gymnasium's MuJoCo envs use float64 observations
        return np.dtype(np.float64), f"assumed float64 (Hopper-v5 could not be built: {type(exc).__name__}: {exc})"


def make_spaces(obs_dtype: np.dtype) -> tuple[Any, Any]:
    from gymnasium import spaces

    obs_space = spaces.Box(-np.inf, np.inf, shape=HOPPER_OBS_SHAPE, dtype=obs_dtype)
    act_space = spaces.Box(-1.0, 1.0, shape=HOPPER_ACT_SHAPE, dtype=np.float32)
    return obs_space, act_space


def make_buffer(kind: str, variant: str, buffer_size: int, obs_dtype: np.dtype) -> Any:
    from stable_baselines3.common.buffers import ReplayBuffer

    from sb3_t4 import SequenceReplayBuffer

    obs_space, act_space = make_spaces(obs_dtype)
    cls = ReplayBuffer if kind == "ReplayBuffer" else SequenceReplayBuffer
    return cls(buffer_size, obs_space, act_space, device="cpu", n_envs=1, **VARIANTS[variant])


def arrays(buffer: Any) -> dict[str, np.ndarray]:
    return {name: value for name, value in vars(buffer).items() if isinstance(value, np.ndarray)}


def describe(buffer: Any) -> dict[str, tuple[tuple[int, ...], np.dtype, int]]:
    """``name -> (shape, dtype, nbytes)`` of every array of a buffer."""
    return {name: (a.shape, a.dtype, a.nbytes) for name, a in arrays(buffer).items()}


def rss_bytes() -> int:
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) * 1024
    raise RuntimeError("VmRSS not found in /proc/self/status")


def child(kind: str, variant: str, buffer_size: int, obs_dtype: str) -> None:
    """Build one buffer in a fresh process, touch every page, report the RSS growth as JSON."""
    # Import everything first so that only the buffer's memory is measured
    import gymnasium  # noqa: F401
    import stable_baselines3  # noqa: F401
    import torch  # noqa: F401

    import sb3_t4  # noqa: F401

    make_spaces(np.dtype(obs_dtype))
    before = rss_bytes()
    buffer = make_buffer(kind, variant, buffer_size, np.dtype(obs_dtype))
    allocated = rss_bytes()
    for value in arrays(buffer).values():
        value.fill(1)
    filled = rss_bytes()
    print(json.dumps({"before": before, "allocated": allocated, "filled": filled, "growth": filled - before}))


def measure_rss(kind: str, variant: str, buffer_size: int, obs_dtype: np.dtype) -> dict[str, int]:
    cmd = [sys.executable, os.path.abspath(__file__), "--child", kind, "--variant", variant]
    cmd += ["--buffer-size", str(buffer_size), "--obs-dtype", obs_dtype.name]
    out = subprocess.run(cmd, check=True, capture_output=True, text=True).stdout
    return json.loads(out.strip().splitlines()[-1])


def versions() -> list[str]:
    return [
        f"{name} {version}"
        for name, version in reporting.versions(
            ("numpy", "torch", "stable-baselines3", "gymnasium", "mujoco", "sb3_t4")
        ).items()
    ]


def hardware() -> list[str]:
    memory = reporting.memory_gib()
    ram = "unknown" if memory is None else f"{memory:.1f} GiB"
    return [platform.platform(), f"CPU: {reporting.cpu_model()}, {os.cpu_count()} logical cores visible", f"RAM: {ram}"]


def mb(n: float) -> str:
    return f"{n / 1e6:,.3f}"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--buffer-size", type=int, default=1_000_000)
    parser.add_argument("--out", type=Path, default=Path(__file__).with_name("buffer_memory.md"))
    parser.add_argument("--child", choices=["ReplayBuffer", "SequenceReplayBuffer"], help=argparse.SUPPRESS)
    parser.add_argument("--variant", choices=list(VARIANTS), default="default", help=argparse.SUPPRESS)
    parser.add_argument("--obs-dtype", default="float64", help=argparse.SUPPRESS)
    args = parser.parse_args()

    if args.child:
        child(args.child, args.variant, args.buffer_size, args.obs_dtype)
        return

    n = args.buffer_size
    obs_dtype, dtype_source = hopper_obs_dtype()
    log_prob_column = n * np.dtype(LOG_PROB_DTYPE).itemsize  # n_envs = 1
    command = "python benchmarks/buffer_memory.py" + ("" if n == 1_000_000 else f" --buffer-size {n}")

    lines = [
        "# Replay buffer memory: `SequenceReplayBuffer` vs SB3 `ReplayBuffer`",
        "",
        "Command (from the repository root):",
        "",
        "```",
        command,
        "```",
        "",
        f"buffer_size = {n:,}, n_envs = 1, Hopper-v5 spaces: observation {HOPPER_OBS_SHAPE} {obs_dtype.name}, "
        f"action {HOPPER_ACT_SHAPE} float32.",
        f"Observation dtype: {dtype_source}.",
        "",
        "Versions: " + ", ".join(versions()) + ".",
        "",
        "Hardware: " + "; ".join(hardware()) + ".",
        "",
        "MB = 10^6 bytes. RSS is read from `/proc/self/status` (VmRSS) in a fresh subprocess per buffer, after importing "
        "numpy, torch, gymnasium, SB3 and sb3_t4, before building the buffer, after building it and after filling every "
        "array with ones (every page touched).",
        "",
        f"Requirement: SequenceReplayBuffer within 5% of ReplayBuffer + one float32 log-prob column "
        f"({n:,} x 4 B = {mb(log_prob_column)} MB).",
        "",
    ]
    summary = []
    for variant, kwargs in VARIANTS.items():
        # Shapes, dtypes and nbytes of every array (np.zeros leaves the pages untouched: nothing resident yet)
        rb_arrays_desc = describe(make_buffer("ReplayBuffer", variant, n, obs_dtype))
        seq_arrays_desc = describe(make_buffer("SequenceReplayBuffer", variant, n, obs_dtype))
        rb_total = sum(nbytes for _, _, nbytes in rb_arrays_desc.values())
        seq_total = sum(nbytes for _, _, nbytes in seq_arrays_desc.values())
        rss_rb = measure_rss("ReplayBuffer", variant, n, obs_dtype)
        rss_seq = measure_rss("SequenceReplayBuffer", variant, n, obs_dtype)
        ratio_nbytes = seq_total / (rb_total + log_prob_column)
        ratio_rss = rss_seq["growth"] / (rss_rb["growth"] + log_prob_column)

        lines += [f"## {variant} ({', '.join(f'{k}={v}' for k, v in kwargs.items())})", "", "### nbytes per array", ""]
        lines += ["| array | shape | dtype | ReplayBuffer (MB) | SequenceReplayBuffer (MB) |", "|---|---|---|---:|---:|"]
        for name in list(rb_arrays_desc) + [k for k in seq_arrays_desc if k not in rb_arrays_desc]:
            shape, dtype, _ = seq_arrays_desc.get(name) or rb_arrays_desc[name]
            rb_cell = mb(rb_arrays_desc[name][2]) if name in rb_arrays_desc else "-"
            seq_cell = mb(seq_arrays_desc[name][2]) if name in seq_arrays_desc else "-"
            lines.append(f"| `{name}` | {shape} | {dtype} | {rb_cell} | {seq_cell} |")
        lines += [
            f"| **total** | | | **{mb(rb_total)}** | **{mb(seq_total)}** |",
            "",
            f"ReplayBuffer + log-prob column = {mb(rb_total + log_prob_column)} MB; "
            f"ratio SequenceReplayBuffer / (ReplayBuffer + log-prob column) = **{ratio_nbytes:.4f}**",
            "",
            "### RSS growth after filling every array with ones (fresh subprocess each)",
            "",
            "| buffer | RSS before (MB) | after construction (MB) | after filling (MB) | growth (MB) |",
            "|---|---:|---:|---:|---:|",
        ]
        for name, r in (("ReplayBuffer", rss_rb), ("SequenceReplayBuffer", rss_seq)):
            lines.append(f"| {name} | {mb(r['before'])} | {mb(r['allocated'])} | {mb(r['filled'])} | {mb(r['growth'])} |")
        lines += [
            "",
            f"ratio SequenceReplayBuffer growth / (ReplayBuffer growth + log-prob column) = **{ratio_rss:.4f}**",
            "",
        ]
        summary.append((variant, ratio_nbytes, ratio_rss))

    ok = all(abs(r - 1.0) <= 0.05 for _, a, b in summary for r in (a, b))
    lines += ["## Summary", "", "| variant | ratio (nbytes) | ratio (RSS growth) | within 5% |", "|---|---:|---:|---|"]
    for variant, a, b in summary:
        lines.append(f"| {variant} | {a:.4f} | {b:.4f} | {'yes' if max(abs(a - 1), abs(b - 1)) <= 0.05 else 'NO'} |")
    lines.append("")
    text = "\n".join(lines)
    args.out.write_text(text)
    print(text)
    print(f"written to {args.out}; requirement {'met' if ok else 'NOT met'}")


if __name__ == "__main__":
    main()
