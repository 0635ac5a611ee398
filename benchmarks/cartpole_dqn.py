"""
Learning benchmark (not CI): ``dqn_t4`` against the zoo's own ``dqn`` on CartPole-v1, through RL Zoo.

Each run is the literal zoo command, one process at a time, with the zoo's CartPole-v1 budget and
hyperparameters (``rl_zoo3/hyperparams/dqn.yml``; ``dqn_t4`` reads sb3_t4's ``hyperparams/dqn_t4.yml``,
the same entry plus ``cap_length: 5``, ``lambda_: 0.7``, ``disagreement: 'paper'``)::

    OMP_NUM_THREADS=1 python -m rl_zoo3.train --algo ALGO --env CartPole-v1 --seed SEED \\
        -f LOGS/seed_SEED --eval-freq 5000 --eval-episodes 10 --num-threads 1

The zoo's ``EvalCallback`` (deterministic policy, a separate evaluation env) writes
``evaluations.npz``; this script reads it and writes the report (Markdown), a CSV of every plotted
number and a PNG of the mean curves (shaded: min-max over seeds).

Usage (the command that produced ``cartpole_dqn.md``; logs go outside the repository)::

    nice -n 10 python benchmarks/cartpole_dqn.py --seeds 0 1 2 --logs /tmp/sb3_t4_cartpole_dqn

``--report-only`` rewrites the report from the logs already there; runs whose final model exists are
not trained again, so an interrupted benchmark resumes where it stopped.
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import shlex
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from sb3_t4.reporting import cpu_model, version_line

HERE = Path(__file__).resolve().parent
ENV_ID = "CartPole-v1"
ALGOS = ("dqn", "dqn_t4")
LABELS = {"dqn": "DQN (zoo `dqn`, one-step)", "dqn_t4": "DQNMultiStep T4 (`dqn_t4`)"}
PLOT_LABELS = {"dqn": "dqn (zoo DQN, one-step)", "dqn_t4": "dqn_t4 (DQNMultiStep, T4)"}


def command(algo: str, seed: int, logs: Path, eval_freq: int, eval_episodes: int, n_timesteps: int | None) -> list[str]:
    cmd = [sys.executable, "-m", "rl_zoo3.train", "--algo", algo, "--env", ENV_ID, "--seed", str(seed)]
    cmd += ["-f", str(logs / f"seed_{seed}"), "--eval-freq", str(eval_freq), "--eval-episodes", str(eval_episodes)]
    cmd += ["--num-threads", "1"]
    if n_timesteps is not None:
        cmd += ["-n", str(n_timesteps)]
    return cmd


def run_dir(logs: Path, algo: str, seed: int) -> Path:
    return logs / f"seed_{seed}" / algo / f"{ENV_ID}_1"


def train(algo: str, seed: int, args: argparse.Namespace) -> None:
    run = run_dir(args.logs, algo, seed)
    if (run / f"{ENV_ID}.zip").is_file() and (run / "timing.json").is_file():
        print(f"{algo} seed {seed}: done already ({run})", flush=True)
        return
    if run.exists():
        raise SystemExit(f"{run} holds an unfinished run: remove {run.parent} and start again")
    cmd = command(algo, seed, args.logs, args.eval_freq, args.eval_episodes, args.n_timesteps)
    env = dict(os.environ, OMP_NUM_THREADS="1", MKL_NUM_THREADS="1")
    print(f"{algo} seed {seed}: {shlex.join(cmd)}", flush=True)
    log = args.logs / f"{algo}_seed_{seed}.log"
    log.parent.mkdir(parents=True, exist_ok=True)
    start = time.perf_counter()
    with open(log, "w") as file:
        subprocess.run(cmd, env=env, stdout=file, stderr=subprocess.STDOUT, check=True)
    wall = time.perf_counter() - start
    (run / "timing.json").write_text(json.dumps({"wall_s": wall}))
    print(f"{algo} seed {seed}: {wall / 60:.1f} min", flush=True)


def load(logs: Path, algo: str, seed: int) -> tuple[np.ndarray, np.ndarray, float | None]:
    """Evaluation timesteps, the mean return of each evaluation, and the run's wall time (s)."""
    run = run_dir(logs, algo, seed)
    data = np.load(run / "evaluations.npz")
    timing = run / "timing.json"
    wall = json.loads(timing.read_text())["wall_s"] if timing.is_file() else None
    return data["timesteps"], data["results"].mean(axis=1), wall


def versions() -> str:
    return version_line(("sb3_t4", "stable-baselines3", "sb3-contrib", "rl_zoo3", "torch", "gymnasium", "numpy"))


def hardware() -> str:
    return f"{cpu_model()}, {os.cpu_count()} CPU(s), one torch thread per run, CPU only"


def report(args: argparse.Namespace) -> None:
    curves: dict[str, dict[int, np.ndarray]] = {algo: {} for algo in ALGOS}
    walls: dict[str, dict[int, float | None]] = {algo: {} for algo in ALGOS}
    timesteps = None
    for algo in ALGOS:
        for seed in args.seeds:
            if not (run_dir(args.logs, algo, seed) / "evaluations.npz").is_file():
                continue
            steps, means, wall = load(args.logs, algo, seed)
            timesteps = steps if timesteps is None or len(steps) > len(timesteps) else timesteps
            curves[algo][seed], walls[algo][seed] = means, wall
    if timesteps is None:
        raise SystemExit(f"no evaluations.npz under {args.logs}")
    complete = {algo: {s: c for s, c in curves[algo].items() if len(c) == len(timesteps)} for algo in ALGOS}

    stem = HERE / "cartpole_dqn"
    rows = []
    for algo in ALGOS:
        for seed, curve in sorted(curves[algo].items()):
            rows += [(algo, str(seed), int(t), float(v)) for t, v in zip(timesteps, curve, strict=False)]
        if complete[algo]:
            stack = np.stack(list(complete[algo].values()))
            for stat, values in (("mean", stack.mean(0)), ("min", stack.min(0)), ("max", stack.max(0))):
                rows += [(algo, stat, int(t), float(v)) for t, v in zip(timesteps, values, strict=True)]
    with open(stem.with_suffix(".csv"), "w", newline="") as file:
        writer = csv.writer(file)
        writer.writerow(["algo", "seed_or_stat", "timesteps", "eval_mean_return"])
        writer.writerows(rows)

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    figure, axis = plt.subplots(figsize=(7, 4.2))
    for algo, color in zip(ALGOS, ("tab:blue", "tab:red"), strict=True):
        if not complete[algo]:
            continue
        stack = np.stack(list(complete[algo].values()))
        axis.plot(timesteps, stack.mean(0), color=color, label=f"{PLOT_LABELS[algo]}, mean of {len(stack)} seeds")
        axis.fill_between(timesteps, stack.min(0), stack.max(0), color=color, alpha=0.2)
    axis.set_xlabel("environment steps")
    axis.set_ylabel(f"eval return (mean of {args.eval_episodes} episodes)")
    axis.set_title(f"{ENV_ID}: RL Zoo dqn vs dqn_t4 (shaded: min-max over seeds)")
    axis.set_ylim(0, 520)
    axis.grid(alpha=0.3)
    axis.legend(loc="lower right")
    figure.tight_layout()
    figure.savefig(stem.with_suffix(".png"), dpi=120)

    example = " ".join(command("{dqn,dqn_t4}", 0, args.logs, args.eval_freq, args.eval_episodes, args.n_timesteps)[1:])
    example = "OMP_NUM_THREADS=1 python " + example.replace("--seed 0", "--seed SEED").replace("seed_0", "seed_SEED")
    budget = f"{args.n_timesteps} steps (reduced, -n)" if args.n_timesteps else "the zoo's dqn.yml budget, n_timesteps 5e4"
    lines = [
        f"# Learning: dqn_t4 vs the zoo's dqn on {ENV_ID}",
        "",
        f"Command: `{args.command}`",
        "",
        f"- each run: `{example}` (seeds {', '.join(map(str, args.seeds))}), one run at a time under `nice -n 10`",
        f"- versions: {versions()}",
        f"- hardware: {hardware()}; the machine was shared with another long benchmark, so wall times are indicative",
        f"- budget and hyperparameters: {budget}; both algorithms use the zoo's CartPole-v1 entry of dqn.yml "
        "(lr 2.3e-3, batch 64, buffer 1e5, learning_starts 1000, target_update_interval 10, train_freq 256, "
        "gradient_steps 128, exploration 0.16 -> 0.04, net_arch [256, 256]); dqn_t4 adds `cap_length: 5`, "
        "`lambda_: 0.7`, `disagreement: 'paper'` (hyperparams/dqn_t4.yml), so only the target differs",
        f"- evaluation: the zoo's EvalCallback every {args.eval_freq} steps, {args.eval_episodes} deterministic episodes "
        "on a separate env (max return 500); the score is the mean return of those episodes; "
        "the final score is the last evaluation (at the end of the budget)",
        "- files: `cartpole_dqn.csv` (every plotted number: per-seed curves and mean/min/max), `cartpole_dqn.png`",
        "",
        "![curves](cartpole_dqn.png)",
        "",
        "## Final evaluation score per seed",
        "",
        "Last evaluation of each seed, their mean and (population) std; the last column averages every evaluation "
        "of the run (the mean curve's area), per seed.",
        "",
        "| algo | " + " | ".join(f"seed {seed}" for seed in args.seeds) + " | mean | std | wall time per run (min) "
        "| mean of all evaluations, per seed |",
        "|---|" + "---:|" * (len(args.seeds) + 4),
    ]
    for algo in ALGOS:
        finals = [complete[algo][seed][-1] if seed in complete[algo] else None for seed in args.seeds]
        known = [value for value in finals if value is not None]
        cells = [f"{value:.1f}" if value is not None else "not run" for value in finals]
        mean = f"{np.mean(known):.1f}" if known else ""
        std = f"{np.std(known):.1f}" if known else ""
        times = [walls[algo].get(seed) for seed in args.seeds]
        wall = ", ".join(f"{t / 60:.1f}" for t in times if t is not None)
        areas = ", ".join(f"{complete[algo][seed].mean():.1f}" for seed in args.seeds if seed in complete[algo])
        lines.append(f"| {LABELS[algo]} | " + " | ".join(cells) + f" | {mean} | {std} | {wall} | {areas} |")
    lines += [
        "",
        "## Mean evaluation curve (mean over seeds; min-max in brackets)",
        "",
        "| timesteps | " + " | ".join(LABELS[algo] for algo in ALGOS) + " |",
        "|---:|" + "---:|" * len(ALGOS),
    ]
    for index, step in enumerate(timesteps):
        cells = []
        for algo in ALGOS:
            if complete[algo]:
                column = np.array([curve[index] for curve in complete[algo].values()])
                cells.append(f"{column.mean():.1f} ({column.min():.0f}-{column.max():.0f})")
            else:
                cells.append("")
        lines.append(f"| {int(step)} | " + " | ".join(cells) + " |")
    missing = [f"{algo} seed {seed}" for algo in ALGOS for seed in args.seeds if seed not in complete[algo]]
    if missing:
        lines += ["", f"Not (fully) run: {', '.join(missing)}."]
    if args.notes:
        lines += ["", "## Notes", "", *args.notes]
    stem.with_suffix(".md").write_text("\n".join(lines) + "\n")
    print(f"wrote {stem.with_suffix('.md')}, .csv, .png")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--logs", type=Path, default=Path("/tmp/sb3_t4_cartpole_dqn"), help="zoo log folder (not committed)")
    parser.add_argument("--eval-freq", type=int, default=5000)
    parser.add_argument("--eval-episodes", type=int, default=10)
    parser.add_argument("-n", "--n-timesteps", type=int, default=None, help="override the zoo's budget (default: keep it)")
    parser.add_argument("--algos", nargs="+", default=list(ALGOS), choices=ALGOS, help="which algorithms to train")
    parser.add_argument("--report-only", action="store_true")
    parser.add_argument("--notes", nargs="*", default=[], help="lines appended to the report")
    parser.add_argument("--command", default="nice -n 10 python benchmarks/cartpole_dqn.py --seeds 0 1 2")
    args = parser.parse_args()
    args.logs = args.logs.resolve()
    if not args.report_only:
        for seed in args.seeds:  # interleaved, so that a cut-short benchmark still compares like with like
            for algo in args.algos:
                train(algo, seed, args)
    report(args)


if __name__ == "__main__":
    main()
