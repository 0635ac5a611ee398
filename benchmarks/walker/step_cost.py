"""
Gradient-step cost of the walker preset's variants on Walker2d-v5, as ratios to one-step SAC's, measured in one run.

Each model is built with its walker settings (the packaged YAML's: SAC batch 100 and lr 1e-3, TQC the zoo's batch 256
and lr 3e-4; ``net_arch=[256, 256]``, fused Adam, one torch thread), fills its buffer with ``--fill`` env steps, and
then ``train()`` is timed for ``--train-steps`` gradient steps, round by round with the models interleaved, so that
every ratio compares timings taken seconds apart. It prices the later variants' runs from the first variants' measured
run times.

    python benchmarks/walker/step_cost.py --out benchmarks/walker/step_cost.md
"""

from __future__ import annotations

import argparse
import csv
import sys
import time
from pathlib import Path

import gymnasium as gym
import numpy as np
import torch as th
from sb3_contrib import TQC
from stable_baselines3 import SAC

from sb3_t4 import SACMultiStep, TQCMultiStep
from sb3_t4.reporting import hardware, versions


def models(seed: int) -> dict[str, object]:
    policy_kwargs = dict(net_arch=[256, 256], optimizer_kwargs=dict(fused=True))
    sac = dict(batch_size=100, learning_rate=1e-3, ent_coef="auto_0.2", policy_kwargs=policy_kwargs, seed=seed)
    tqc = dict(policy_kwargs=policy_kwargs, seed=seed)  # sb3-contrib's defaults are the zoo's tqc.yml MuJoCo entry
    trace = dict(operator="t4", lambda_=0.7)
    return {
        "sac": SAC("MlpPolicy", gym.make("Walker2d-v5"), **sac),
        "sac_t4": SACMultiStep("MlpPolicy", gym.make("Walker2d-v5"), cap_length=5, **trace, **sac),
        "sac_t4_k20_c8": SACMultiStep("MlpPolicy", gym.make("Walker2d-v5"), cap_length=20, chunk_length=8, **trace, **sac),
        "tqc": TQC("MlpPolicy", gym.make("Walker2d-v5"), **tqc),
        "tqc_t4": TQCMultiStep("MlpPolicy", gym.make("Walker2d-v5"), cap_length=5, **trace, **tqc),
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--fill", type=int, default=1100, help="env steps collected before the timing")
    parser.add_argument("--train-steps", type=int, default=40, help="gradient steps per timed train() call")
    parser.add_argument("--rounds", type=int, default=7)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path, default=Path("step_cost.md"))
    parser.add_argument("--note", default="", help="a line on the conditions of the run")
    args = parser.parse_args(argv)
    th.set_num_threads(1)
    built = models(args.seed)
    for model in built.values():
        model.learning_starts = args.fill - 100
        model.learn(args.fill)
    seconds: dict[str, list[float]] = {name: [] for name in built}
    for _ in range(args.rounds):
        for name, model in built.items():
            start = time.perf_counter()
            model.train(gradient_steps=args.train_steps, batch_size=model.batch_size)
            seconds[name].append((time.perf_counter() - start) / args.train_steps)
    base = np.array(seconds["sac"])
    rows = []
    for name, values in seconds.items():
        ratio = np.array(values) / base
        rows.append(
            {
                "variant": name,
                "batch_size": built[name].batch_size,
                "ms_per_step": round(1e3 * float(np.median(values)), 2),
                "ratio_to_sac": round(float(np.median(ratio)), 2),
                "ratio_min": round(float(ratio.min()), 2),
                "ratio_max": round(float(ratio.max()), 2),
            }
        )
    args.out.parent.mkdir(parents=True, exist_ok=True)
    with open(args.out.with_suffix(".csv"), "w", newline="") as file:
        writer = csv.DictWriter(file, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)
    command = "python " + " ".join([sys.argv[0], *(argv if argv is not None else sys.argv[1:])])
    lines = [
        "# Gradient-step cost of the walker variants on Walker2d-v5",
        "",
        f"- command: `{command}`",
        f"- versions: {', '.join(f'{k} {v}' for k, v in versions().items())}",
        f"- hardware: {hardware()}; written {time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}",
        f"- {args.rounds} rounds of {args.train_steps} gradient steps per model, models interleaved in each round, "
        f"after {args.fill} env steps; ratios are per round, to one-step SAC's step of the same round",
    ]
    if args.note:
        lines.append(f"- conditions: {args.note}")
    lines += [
        "",
        "| variant | batch | ms per gradient step (median) | ratio to SAC (median) | ratio range |",
        "|---|---|---|---|---|",
    ]
    lines += [
        f"| `{r['variant']}` | {r['batch_size']} | {r['ms_per_step']} | {r['ratio_to_sac']} | "
        f"{r['ratio_min']}-{r['ratio_max']} |"
        for r in rows
    ]
    args.out.write_text("\n".join(lines) + "\n")
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
