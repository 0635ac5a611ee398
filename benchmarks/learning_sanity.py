"""
Learning sanity run: SACMultiStep(operator="t4") against SB3 SAC on Pendulum-v1.

Both with ``learning_rate=1e-3`` and SB3's SAC defaults otherwise, seeds 0, 1, 2, 20k env
steps. At 2k, 4k, 6k, 10k and 20k steps the deterministic policy is evaluated for 10
episodes on a separate Pendulum-v1 env whose episode ``e`` is reset with seed
``10_000 + 100 * seed + e`` (the same start states for both algorithms and at every
evaluation point). Criterion (issue): t4's mean evaluation return is above -250 at 6k
and at 20k steps on at least 2 of the 3 seeds.

Usage (the command that produced ``learning_sanity.md``)::

    python benchmarks/learning_sanity.py --seeds 0 1 2 --workers 2 --out benchmarks/learning_sanity.md
"""

from __future__ import annotations

import argparse
import csv
import multiprocessing as mp
import os
import platform
import sys
import time
import warnings
from typing import Any

import gymnasium as gym
import numpy as np
import stable_baselines3
import torch as th
from stable_baselines3 import SAC
from stable_baselines3.common.logger import Logger

import sb3_t4
from sb3_t4 import SACMultiStep
from sb3_t4.reporting import cpu_model

ALGOS = ("SACMultiStep t4", "SB3 SAC")


class CaptureLogger(Logger):
    """An SB3 logger without outputs that keeps the trace statistics it is given."""

    keys = ("train/trace_length", "train/disagreement", "train/trace_coef")

    def __init__(self) -> None:
        super().__init__(folder=None, output_formats=[])
        self.captured: dict[str, list[float]] = {key: [] for key in self.keys}

    def record(self, key: str, value: Any, exclude: str | tuple[str, ...] | None = None) -> None:
        if key in self.captured:
            self.captured[key].append(float(value))
        super().record(key, value, exclude)


def evaluate(model: Any, env_id: str, seed: int, episodes: int) -> tuple[float, float]:
    """Mean and std of the undiscounted return of the deterministic policy over ``episodes`` episodes."""
    env = gym.make(env_id)
    returns = []
    for episode in range(episodes):
        obs, _ = env.reset(seed=10_000 + 100 * seed + episode)
        total, done = 0.0, False
        while not done:
            action, _ = model.predict(obs, deterministic=True)
            obs, reward, terminated, truncated, _ = env.step(action)
            total += float(reward)
            done = terminated or truncated
        returns.append(total)
    env.close()
    return float(np.mean(returns)), float(np.std(returns))


def run(job: tuple[str, int, dict[str, Any]]) -> dict[str, Any]:
    algo, seed, cfg = job
    warnings.filterwarnings("ignore")
    th.set_num_threads(cfg["threads"])
    env = gym.make(cfg["env"])
    kwargs: dict[str, Any] = dict(learning_rate=cfg["lr"], seed=seed, device="cpu", verbose=0)
    if algo == "SACMultiStep t4":
        model: Any = SACMultiStep("MlpPolicy", env, operator="t4", **kwargs)
    else:
        model = SAC("MlpPolicy", env, **kwargs)
    logger = CaptureLogger()
    model.set_logger(logger)
    start = time.perf_counter()
    done_steps = 0
    evals: dict[int, tuple[float, float]] = {}
    trace: dict[int, dict[str, float | None]] = {}
    for point in cfg["eval_at"]:
        for values in logger.captured.values():
            values.clear()
        model.learn(point - done_steps, reset_num_timesteps=done_steps == 0)
        done_steps = point
        evals[point] = evaluate(model, cfg["env"], seed, cfg["episodes"])
        trace[point] = {k: (float(np.mean(v)) if v else None) for k, v in logger.captured.items()}
        elapsed = time.perf_counter() - start
        print(f"{algo} seed {seed}: {point} steps, return {evals[point][0]:.1f} ({elapsed:.0f} s)", flush=True)
    return dict(algo=algo, seed=seed, evals=evals, trace=trace, wall_s=time.perf_counter() - start)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description="SACMultiStep t4 vs SB3 SAC on Pendulum-v1")
    parser.add_argument("--env", default="Pendulum-v1")
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--eval-at", type=int, nargs="+", default=[2000, 4000, 6000, 10000, 20000])
    parser.add_argument("--episodes", type=int, default=10)
    parser.add_argument("--lr", type=float, default=1e-3)
    parser.add_argument("--threshold", type=float, default=-250.0)
    parser.add_argument("--criterion-at", type=int, nargs="+", default=[6000, 20000])
    parser.add_argument("--min-seeds", type=int, default=2)
    parser.add_argument("--workers", type=int, default=2, help="parallel processes (one torch thread each)")
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--out", default="benchmarks/learning_sanity.md")
    args = parser.parse_args(argv)
    command = "python " + " ".join([sys.argv[0], *(argv if argv is not None else sys.argv[1:])])
    eval_at = sorted(args.eval_at)
    cfg = dict(env=args.env, lr=args.lr, eval_at=eval_at, episodes=args.episodes, threads=args.threads)

    started = time.perf_counter()
    jobs = [(algo, seed, cfg) for seed in args.seeds for algo in ALGOS]
    with mp.get_context("spawn").Pool(args.workers) as pool:
        results = pool.map(run, jobs, chunksize=1)
    elapsed = time.perf_counter() - started

    def passes(result: dict[str, Any]) -> bool:
        return all(result["evals"][point][0] > args.threshold for point in args.criterion_at)

    rows = []
    for result in results:
        row: dict[str, Any] = dict(algo=result["algo"], seed=result["seed"])
        for point in eval_at:
            row[f"return_{point}"] = result["evals"][point][0]
            row[f"std_{point}"] = result["evals"][point][1]
        row["criterion_met"] = passes(result)
        row["trace_length_last_chunk"] = result["trace"][eval_at[-1]]["train/trace_length"]
        row["disagreement_last_chunk"] = result["trace"][eval_at[-1]]["train/disagreement"]
        row["wall_s"] = result["wall_s"]
        rows.append(row)
    csv_path = args.out.rsplit(".", 1)[0] + ".csv"
    with open(csv_path, "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)

    verdicts = {}
    for algo in ALGOS:
        n_pass = sum(passes(r) for r in results if r["algo"] == algo)
        verdicts[algo] = (n_pass, n_pass >= args.min_seeds)
    at = " and ".join(f"{p / 1000:g}k" for p in args.criterion_at)
    md = [
        f"# Learning sanity: SACMultiStep t4 vs SB3 SAC on {args.env}",
        "",
        f"Command: `{command}`",
        "",
        f"- versions: python {platform.python_version()}, torch {th.__version__}, stable-baselines3 "
        f"{stable_baselines3.__version__}, gymnasium {gym.__version__}, sb3_t4 {sb3_t4.__version__}",
        f"- hardware: {cpu_model()}, {os.cpu_count()} CPU(s); "
        f"device cpu; {args.workers} runs in parallel, `torch.set_num_threads({args.threads})` "
        "each; the machine was shared with other jobs",
        f"- both algorithms: `learning_rate={args.lr}`; SB3 SAC defaults otherwise: `MlpPolicy` "
        "(`net_arch=[256, 256]`, ReLU), `buffer_size=1_000_000`, `learning_starts=100`, `batch_size=256`, "
        "`tau=0.005`, `gamma=0.99`, `train_freq=1`, `gradient_steps=1`, `ent_coef='auto'`, `target_entropy='auto'`, "
        "no action noise, no gSDE",
        "- SACMultiStep: `operator='t4'`, `cap_length=5`, `lambda_=0.7`, `disagreement='paper'` (the class defaults)",
        f"- seeds {args.seeds} (the `seed=` of the model); evaluation: deterministic policy, {args.episodes} episodes on a "
        "separate env, episode e reset with seed 10000 + 100 * seed + e (the same start states for both algorithms "
        f"and every evaluation point); evaluated after {', '.join(str(p) for p in eval_at)} env steps",
        f"- criterion (issue): t4's mean evaluation return > {args.threshold:g} at {at} steps on at least "
        f"{args.min_seeds} of {len(args.seeds)} seeds",
        f"- total wall time: {elapsed / 60:.1f} min",
        "",
        "## Verdict",
        "",
    ]
    for algo in ALGOS:
        n_pass, ok = verdicts[algo]
        label = "criterion" if algo == "SACMultiStep t4" else "same test, for reference"
        md.append(
            f"- {algo}: {n_pass} of {len(args.seeds)} seeds above {args.threshold:g} at {at} -> "
            f"{label} {'**met**' if ok else '**not met**'}"
        )
    md += ["", "## Mean evaluation return per seed (std over the episodes in brackets)", ""]
    md.append(
        "| algorithm | seed | "
        + " | ".join(f"{p / 1000:g}k" for p in eval_at)
        + f" | > {args.threshold:g} at {at} | trace length (last chunk) | p (last chunk) | wall s |"
    )
    md.append("|---|---:|" + "---:|" * len(eval_at) + ":---:|---:|---:|---:|")
    for seed in args.seeds:
        for algo in ALGOS:
            row = next(r for r in rows if r["algo"] == algo and r["seed"] == seed)
            cells = " | ".join(f"{row[f'return_{p}']:.1f} ({row[f'std_{p}']:.0f})" for p in eval_at)
            tl, dp = row["trace_length_last_chunk"], row["disagreement_last_chunk"]
            md.append(
                f"| {algo} | {seed} | {cells} | {'yes' if row['criterion_met'] else 'no'} | "
                f"{'' if tl is None else f'{tl:.2f}'} | {'' if dp is None else f'{dp:.2f}'} | {row['wall_s']:.0f} |"
            )
    md += ["", f"CSV beside this file: `{csv_path.rsplit('/', 1)[-1]}`.", ""]
    with open(args.out, "w") as f:
        f.write("\n".join(md))
    print(f"wrote {args.out} in {elapsed / 60:.1f} min", flush=True)


if __name__ == "__main__":
    main()
