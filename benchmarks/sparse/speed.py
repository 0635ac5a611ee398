"""
Training speed on the sparse preset's DeepMind Control task against Hopper-v5, to size the ``sparse`` preset.

Per env and algorithm: SB3's SAC and SACMultiStep(operator="t4") with the preset's network (``[256, 256]``, fused Adam,
batch 100, one gradient step per env step), ``--steps`` timed steps after a 300-step warm-up, ``--repeats`` times,
alternating the envs so that both see the same load. Reports env steps per CPU-second of the process
(``time.process_time``, which the sharing of the cores with other processes affects much less than wall time) and per
wall second, plus the env alone (uniform-random actions). Writes a Markdown table.

    python benchmarks/sparse/speed.py --out benchmarks/sparse/speed.md
"""

from __future__ import annotations

import argparse
import platform
import time
from pathlib import Path

import gymnasium as gym
import numpy as np
import torch as th

import sb3_t4.envs  # noqa: F401  (the dmc-* ids)

ENVS = ("dmc-cartpole-swingup_sparse-v0", "Hopper-v5")


def env_speed(env_id: str, steps: int) -> float:
    env = gym.make(env_id)
    env.reset(seed=0)
    env.action_space.seed(0)
    start = time.process_time()
    for _ in range(steps):
        _, _, terminated, truncated, _ = env.step(env.action_space.sample())
        if terminated or truncated:
            env.reset()
    return steps / (time.process_time() - start)


def train_speed(env_id: str, algo: str, steps: int) -> tuple[float, float]:
    from stable_baselines3 import SAC

    from sb3_t4 import SACMultiStep

    kwargs = dict(
        learning_rate=1e-3,
        batch_size=100,
        learning_starts=100,
        ent_coef="auto_0.2",
        seed=0,
        device="cpu",
        policy_kwargs=dict(net_arch=[256, 256], optimizer_kwargs=dict(fused=True)),
    )
    model = (
        SACMultiStep("MlpPolicy", env_id, operator="t4", **kwargs) if algo == "sac_t4" else SAC("MlpPolicy", env_id, **kwargs)
    )
    model.learn(300)
    cpu, wall = time.process_time(), time.time()
    model.learn(steps, reset_num_timesteps=False)
    return steps / (time.process_time() - cpu), steps / (time.time() - wall)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.strip().splitlines()[0])
    parser.add_argument("--steps", type=int, default=1000)
    parser.add_argument("--repeats", type=int, default=2)
    parser.add_argument("--out", type=Path, default=Path("benchmarks/sparse/speed.md"))
    args = parser.parse_args()
    th.set_num_threads(1)
    rows: dict[tuple[str, str], list[tuple[float, float]]] = {}
    for _ in range(args.repeats):
        for env_id in ENVS:
            for algo in ("sac", "sac_t4"):
                rows.setdefault((env_id, algo), []).append(train_speed(env_id, algo, args.steps))
                print(env_id, algo, rows[(env_id, algo)][-1], flush=True)
    lines = [
        "# Training speed: DeepMind Control cartpole swingup_sparse against Hopper-v5",
        "",
        "```bash",
        f"python benchmarks/sparse/speed.py --steps {args.steps} --repeats {args.repeats} --out {args.out}",
        "```",
        "",
        f"torch {th.__version__}, one thread; {platform.processor() or platform.machine()}; "
        f"written {time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}",
        "",
        "| env | what | steps per CPU-second (mean of repeats) | steps per wall second |",
        "|---|---|---:|---:|",
    ]
    for env_id in ENVS:
        lines.append(f"| {env_id} | env alone (random actions) | {env_speed(env_id, 5 * args.steps):.0f} | |")
    for (env_id, algo), values in rows.items():
        cpu, wall = np.mean(values, axis=0)
        lines.append(f"| {env_id} | {algo} training | {cpu:.1f} | {wall:.1f} |")
    for algo in ("sac", "sac_t4"):
        ratio = np.mean([v[0] for v in rows[(ENVS[0], algo)]]) / np.mean([v[0] for v in rows[(ENVS[1], algo)]])
        lines.append("")
        lines.append(f"{algo}: DMC / Hopper speed ratio (CPU time) {ratio:.2f}")
    args.out.write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
