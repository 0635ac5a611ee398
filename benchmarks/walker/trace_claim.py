"""
The truncation-length claim of the paper's Figure 4 (right), read by the rule that benchmarks/walker/README.md fixed
before the runs finished: "the effective horizon contracts as the target policy aligns with the behavior policy" is
*supported* for a T4 variant if its mean truncation length (``train/trace_length``, averaged over seeds) in the last
10k training steps is below its value in the first 10k steps after the warm-up by more than the spread across seeds
(one standard deviation of the seed means), *contradicted* if it is above by as much, *undecided* otherwise.

The spread is taken as the larger of the two intervals' standard deviations of the seed means (ddof 1), the stricter
reading; the standard deviation of the per-seed change is printed beside it.

    python benchmarks/walker/trace_claim.py --log-dir /root/t4-bench/walker/logs --out benchmarks/walker/trace_claim.md
"""

from __future__ import annotations

import argparse
import shlex
import sys
from pathlib import Path

import numpy as np

from sb3_t4.experiments.analysis import load_runs

TAG = "train/trace_length"


def interval_mean(steps: np.ndarray, values: np.ndarray, low: int, high: int) -> float:
    """The mean of the values logged at steps in ``(low, high]``."""
    inside = (steps > low) & (steps <= high)
    if not inside.any():
        raise ValueError(f"no {TAG} logged in ({low}, {high}]")
    return float(np.mean(values[inside]))


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    parser = argparse.ArgumentParser(description=__doc__.strip().splitlines()[0])
    parser.add_argument("--log-dir", nargs="+", required=True)
    parser.add_argument("--preset", default="walker")
    parser.add_argument(
        "--variants", nargs="+", help="T4 variants to read (default: every run logging the trace keys whose operator is t4)"
    )
    parser.add_argument("--warmup", type=int, default=10_000, help="learning_starts: the first interval starts there")
    parser.add_argument("--window", type=int, default=10_000)
    parser.add_argument("--out", type=Path)
    args = parser.parse_args(argv)

    runs = [run for run in load_runs(args.log_dir, preset=args.preset) if TAG in run.scalars]
    if args.variants:
        runs = [run for run in runs if run.variant in args.variants]
    else:
        runs = [run for run in runs if run.operator == "t4"]
    lines = [
        "# Truncation length over training: the Figure 4 (right) claim",
        "",
        "Command: `python benchmarks/walker/trace_claim.py " + " ".join(shlex.quote(a) for a in argv) + "`",
        "",
        f"Mean `{TAG}` per seed in the first {args.window} training steps after the warm-up "
        f"(env steps ({args.warmup}, {args.warmup + args.window}]) and in the last {args.window} "
        "(up to each run's budget); spread: the larger of the two intervals' standard deviations of the seed means. "
        'Rule: benchmarks/walker/README.md, "How each claim will be read".',
        "",
        "| variant | seeds | first (per seed) | last (per seed) | first mean | last mean | change | spread | sd of change "
        "| reading |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for variant in sorted({run.variant for run in runs}):
        mine = sorted((run for run in runs if run.variant == variant), key=lambda run: run.seed)
        first, last = [], []
        for run in mine:
            steps, values = run.scalars[TAG]
            budget = int(run.record["steps"])
            first.append(interval_mean(steps, values, args.warmup, args.warmup + args.window))
            last.append(interval_mean(steps, values, budget - args.window, budget))
        first_a, last_a = np.array(first), np.array(last)
        change = float(last_a.mean() - first_a.mean())
        spread = float(max(first_a.std(ddof=1), last_a.std(ddof=1))) if len(mine) > 1 else float("nan")
        sd_change = float((last_a - first_a).std(ddof=1)) if len(mine) > 1 else float("nan")
        if not np.isfinite(spread):
            reading = "undecided (one seed)"
        elif change < -spread:
            reading = "supported"
        elif change > spread:
            reading = "contradicted"
        else:
            reading = "undecided"
        lines.append(
            f"| {variant} | {', '.join(str(run.seed) for run in mine)} | {', '.join(f'{v:.2f}' for v in first)} | "
            f"{', '.join(f'{v:.2f}' for v in last)} | {first_a.mean():.2f} | {last_a.mean():.2f} | {change:+.2f} | "
            f"{spread:.2f} | {sd_change:.2f} | **{reading}** |"
        )
    text = "\n".join(lines) + "\n"
    print(text)
    if args.out:
        args.out.write_text(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
