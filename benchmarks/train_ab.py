"""
Interleaved A/B of the gradient step of two source trees of sb3_t4 (say, two commits), for a redesign that must not
slow training down: each tree runs ``model.train(30, batch)`` in a fresh subprocess, the trees alternate, and each
pair's ratio (B / A) is taken within the pair, so that machine drift between pairs cancels.

Usage (the command that produced ``train_ab.md``)::

    mkdir -p /tmp/ab/a /tmp/ab/b
    git archive 2037996 sb3_t4 | tar -x -C /tmp/ab/a && git archive 8cc0730 sb3_t4 | tar -x -C /tmp/ab/b
    python benchmarks/train_ab.py /tmp/ab/a /tmp/ab/b --pairs 6 --out benchmarks/train_ab.md

Each subprocess builds SACMultiStep (t4, retrace) and TD3MultiStep (t4) on Hopper-v5 with K = 5, lambda 0.7,
net [256, 256] and batch 100, fills the buffer with 2000 uniformly random steps, warms up with ``train(10)`` and
reports the median over 5 timed ``train(30)`` calls of the time per gradient step, on one torch thread.
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import time
from pathlib import Path

CONFIGS = (("sac_t4", "SACMultiStep", "t4"), ("sac_retrace", "SACMultiStep", "retrace"), ("td3_t4", "TD3MultiStep", "t4"))

WORKER = """
import json, sys, time
sys.path.insert(0, {src!r})
import numpy as np, torch as th
th.set_num_threads(1)
import sb3_t4
assert sb3_t4.__file__.startswith({src!r}), sb3_t4.__file__
from stable_baselines3.common.logger import Logger
from stable_baselines3.common.noise import NormalActionNoise
out = {{}}
for name, cls_name, operator in {configs!r}:
    cls = getattr(sb3_t4, cls_name)
    kwargs = dict(learning_starts=2000, buffer_size=100_000, batch_size={batch}, seed=0, operator=operator,
                  cap_length=5, lambda_=0.7, policy_kwargs=dict(net_arch=[256, 256]))
    if cls_name == "TD3MultiStep":
        kwargs["action_noise"] = NormalActionNoise(np.zeros(3), 0.1 * np.ones(3))
    model = cls("MlpPolicy", "Hopper-v5", **kwargs)
    model.set_logger(Logger(folder=None, output_formats=[]))
    model.learn(2000)
    model.train(10, {batch})
    times = []
    for _ in range(5):
        start = time.perf_counter()
        model.train(30, {batch})
        times.append((time.perf_counter() - start) / 30 * 1000)
    out[name] = float(np.median(times))
print(json.dumps(out))
"""


def measure(src: Path, batch: int) -> dict[str, float]:
    code = WORKER.format(src=str(src.resolve()), configs=CONFIGS, batch=batch)
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    return json.loads(result.stdout.strip().splitlines()[-1])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.strip().splitlines()[0])
    parser.add_argument("a", type=Path, help="folder holding the first tree's sb3_t4/")
    parser.add_argument("b", type=Path, help="folder holding the second tree's sb3_t4/")
    parser.add_argument("--pairs", type=int, default=6)
    parser.add_argument("--batch-size", type=int, default=100)
    parser.add_argument("--out", type=Path, default=None)
    args = parser.parse_args()
    start = time.time()
    pairs = []
    for i in range(args.pairs):
        a, b = measure(args.a, args.batch_size), measure(args.b, args.batch_size)
        pairs.append((a, b))
        print(f"pair {i + 1}: " + ", ".join(f"{k} {a[k]:.2f} -> {b[k]:.2f} ms" for k in a), flush=True)
    lines = [
        "# Gradient-step time of two source trees, interleaved",
        "",
        f"Command: `python benchmarks/train_ab.py {args.a} {args.b} --pairs {args.pairs} --batch-size {args.batch_size}"
        + (f" --out {args.out}`" if args.out else "`"),
        "",
        f"{args.pairs} pairs, A then B in fresh subprocesses; {time.time() - start:.0f} s in all.",
        "",
        "| configuration | A median (ms/step) | B median (ms/step) | B / A, median of the pair ratios | range |",
        "|---|---:|---:|---:|---:|",
    ]
    for name, _, _ in CONFIGS:
        ratios = [b[name] / a[name] for a, b in pairs]
        a_median = statistics.median(a[name] for a, _ in pairs)
        b_median = statistics.median(b[name] for _, b in pairs)
        lines.append(
            f"| {name} | {a_median:.2f} | {b_median:.2f} | {statistics.median(ratios):.3f} | "
            f"{min(ratios):.2f}-{max(ratios):.2f} |"
        )
    text = "\n".join(lines) + "\n"
    print(text)
    if args.out:
        args.out.write_text(text)


if __name__ == "__main__":
    main()
