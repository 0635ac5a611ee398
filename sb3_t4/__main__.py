"""
Train ``SACMultiStep`` (T4 by default) on a small environment and print its evaluation return.

    python -m sb3_t4 --env Pendulum-v1 --steps 10000
"""

from __future__ import annotations

import argparse
import ast
from typing import Any, cast

import torch as th
from stable_baselines3.common.evaluation import evaluate_policy
from stable_baselines3.common.monitor import Monitor

from sb3_t4.algorithms.sac import SACMultiStep
from sb3_t4.operators import DISAGREEMENTS, OPERATORS


def _option(parser: argparse.ArgumentParser, text: str) -> tuple[str, Any]:
    """``NAME=VALUE`` of ``--operator-option``, the value as a Python literal when it reads as one."""
    name, sep, value = text.partition("=")
    if not sep or not name:
        parser.error(f"--operator-option expects NAME=VALUE, got {text!r}")
    try:
        return name, ast.literal_eval(value)
    except (ValueError, SyntaxError):
        return name, value


def build_parser() -> argparse.ArgumentParser:
    """The parser of ``python -m sb3_t4``."""
    parser = argparse.ArgumentParser(prog="python -m sb3_t4", description=(__doc__ or "").strip().splitlines()[0])
    parser.add_argument("--env", default="Pendulum-v1", help="Gymnasium id (continuous actions)")
    parser.add_argument("--operator", default="t4", choices=sorted(OPERATORS))
    parser.add_argument("--steps", type=int, default=10_000, help="environment steps")
    parser.add_argument("--cap-length", type=int, default=5)
    parser.add_argument("--lambda", dest="lambda_", type=float, default=0.7)
    parser.add_argument(
        "--chunk-length", type=int, default=1, help="sequence sampling: starts per chunk (default 1, independent segments)"
    )
    parser.add_argument("--disagreement", default=None, choices=DISAGREEMENTS, help="T4's proxy (default: paper)")
    parser.add_argument(
        "--operator-option",
        action="append",
        default=[],
        metavar="NAME=VALUE",
        help="an option of the operator (operator_kwargs; VALUE read as a Python literal, else as a string), repeatable",
    )
    parser.add_argument("--learning-rate", type=float, default=1e-3)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--eval-episodes", type=int, default=10)
    parser.add_argument("--save", default=None, help="where to save the trained model (.zip)")
    parser.add_argument("--no-progress", action="store_true", help="hide the progress bar")
    parser.add_argument(
        "--num-threads",
        type=int,
        default=1,
        help="torch CPU threads (small MLPs run fastest on one; <= 0 keeps torch's default)",
    )
    return parser


def main(argv: list[str] | None = None) -> float:
    """Train and evaluate as the command line says; the mean evaluation return."""
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.num_threads > 0:
        th.set_num_threads(args.num_threads)

    operator_kwargs = dict(_option(parser, text) for text in args.operator_option)
    if args.disagreement is not None:
        operator_kwargs["disagreement"] = args.disagreement
    try:
        model = SACMultiStep(
            "MlpPolicy",
            args.env,
            operator=args.operator,
            cap_length=args.cap_length,
            lambda_=args.lambda_,
            operator_kwargs=operator_kwargs,
            chunk_length=args.chunk_length,
            learning_rate=args.learning_rate,
            seed=args.seed,
            verbose=0,
        )
    except ValueError as error:  # a bad trace argument or operator option: one line, exit status 2
        parser.error(str(error))
    model.learn(args.steps, progress_bar=not args.no_progress)
    if args.save:
        model.save(args.save)

    import gymnasium as gym

    eval_env = Monitor(gym.make(args.env))
    eval_env.reset(seed=args.seed + 10_000)
    # SB3 types the result as floats or, with return_episode_rewards=True, lists of them: floats here
    mean_return, std_return = cast(
        tuple[float, float], evaluate_policy(model, eval_env, n_eval_episodes=args.eval_episodes, deterministic=True)
    )
    print(
        f"SACMultiStep(operator={args.operator!r}) on {args.env} after {args.steps} steps: "
        f"evaluation return {mean_return:.1f} +/- {std_return:.1f} over {args.eval_episodes} episodes"
    )
    return float(mean_return)


if __name__ == "__main__":
    main()
