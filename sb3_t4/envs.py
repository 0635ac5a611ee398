"""
DeepMind Control Suite tasks as ordinary Gymnasium ids with flat state observations.

``dmc-<domain>-<task>-v0`` (for example ``dmc-cartpole-swingup_sparse-v0``) builds the suite's task with
``dm_control.suite.load``, converts it to the Gymnasium API with Shimmy's ``DmControlCompatibilityV0`` (the maintained
bindings) and flattens the observation dictionary into one ``float64`` Box (:class:`gymnasium.wrappers.FlattenObservation`,
in the order of the suite's observation spec), so that ``MlpPolicy`` works. Episodes are the suite's: 1000 control
steps, ended by a time limit (``truncated=True``; the suite's tasks that can terminate report ``terminated=True``),
and rewards in [0, 1] per step, so returns lie in [0, 1000].

Install the ``dmc`` extra (``pip install "sb3_t4[dmc]"``: dm-control and shimmy). Registering the ids is cheap:
dm_control and shimmy are imported only when an environment is made.

- RL Zoo: ``--gym-packages sb3_t4.envs`` (importing the module registers the ids); the zoo also finds them without the
  flag, since :func:`sb3_t4.zoo.register` (run by the import hook) registers them;
- Stable-Baselines3 directly: ``import sb3_t4.envs`` before ``SACMultiStep("MlpPolicy", "dmc-cartpole-swingup_sparse-v0")``,
  or pass ``make_dmc("cartpole", "swingup_sparse")``.

The task's random state is seeded by ``reset(seed=...)`` (Shimmy replaces the task's ``RandomState``), so seeded
resets reproduce the initial states.
"""

from __future__ import annotations

import warnings
from typing import Any

import gymnasium as gym

__all__ = ["DMC_TASKS", "PREFIX", "dmc_id", "make_dmc", "parse_dmc_id", "register_envs"]

PREFIX = "dmc"
VERSION = 0

#: The suite's tasks (``dm_control.suite.ALL_TASKS`` of dm-control 1.0.52) that get an id.
DMC_TASKS: tuple[tuple[str, str], ...] = (
    ("acrobot", "swingup"),
    ("acrobot", "swingup_sparse"),
    ("ball_in_cup", "catch"),
    ("cartpole", "balance"),
    ("cartpole", "balance_sparse"),
    ("cartpole", "swingup"),
    ("cartpole", "swingup_sparse"),
    ("cartpole", "two_poles"),
    ("cartpole", "three_poles"),
    ("cheetah", "run"),
    ("dog", "stand"),
    ("dog", "walk"),
    ("dog", "trot"),
    ("dog", "run"),
    ("dog", "fetch"),
    ("finger", "spin"),
    ("finger", "turn_easy"),
    ("finger", "turn_hard"),
    ("fish", "upright"),
    ("fish", "swim"),
    ("hopper", "stand"),
    ("hopper", "hop"),
    ("humanoid", "stand"),
    ("humanoid", "walk"),
    ("humanoid", "run"),
    ("humanoid", "run_pure_state"),
    ("humanoid_CMU", "stand"),
    ("humanoid_CMU", "walk"),
    ("humanoid_CMU", "run"),
    ("lqr", "lqr_2_1"),
    ("lqr", "lqr_6_2"),
    ("manipulator", "bring_ball"),
    ("manipulator", "bring_peg"),
    ("manipulator", "insert_ball"),
    ("manipulator", "insert_peg"),
    ("pendulum", "swingup"),
    ("point_mass", "easy"),
    ("point_mass", "hard"),
    ("quadruped", "walk"),
    ("quadruped", "run"),
    ("quadruped", "escape"),
    ("quadruped", "fetch"),
    ("reacher", "easy"),
    ("reacher", "hard"),
    ("stacker", "stack_2"),
    ("stacker", "stack_4"),
    ("swimmer", "swimmer6"),
    ("swimmer", "swimmer15"),
    ("walker", "stand"),
    ("walker", "walk"),
    ("walker", "run"),
)

_INSTALL = 'pip install "sb3_t4[dmc]"  (dm-control and shimmy)'


def dmc_id(domain: str, task: str) -> str:
    """``("cartpole", "swingup_sparse")`` -> ``"dmc-cartpole-swingup_sparse-v0"``."""
    return f"{PREFIX}-{domain}-{task}-v{VERSION}"


def parse_dmc_id(env_id: str) -> tuple[str, str]:
    """
    The ``(domain, task)`` of an id made by :func:`dmc_id`.

    :raises ValueError: ``env_id`` is not a registered DeepMind Control id
    """
    for domain, task in DMC_TASKS:
        if dmc_id(domain, task) == env_id:
            return domain, task
    raise ValueError(
        f"{env_id!r} is not a DeepMind Control id of sb3_t4.envs (expected e.g. {dmc_id('cartpole', 'swingup')!r})"
    )


def _import_dm_control() -> tuple[Any, Any]:
    """``dm_control.suite`` and Shimmy's ``DmControlCompatibilityV0``, with an install hint when they are missing."""
    try:
        with warnings.catch_warnings():
            # dm_control probes the OpenGL backends at import; without a display GLFW warns, which is harmless
            # for state observations (rendering still works with MUJOCO_GL=egl or osmesa)
            warnings.simplefilter("ignore")
            from dm_control import suite
            from shimmy.dm_control_compatibility import DmControlCompatibilityV0
    except ImportError as error:
        raise ImportError(f"DeepMind Control tasks need dm-control and shimmy: {_INSTALL} ({error})") from error
    return suite, DmControlCompatibilityV0


def make_dmc(
    domain: str,
    task: str,
    render_mode: str | None = None,
    task_kwargs: dict[str, Any] | None = None,
    environment_kwargs: dict[str, Any] | None = None,
    flatten: bool = True,
) -> gym.Env:
    """
    A DeepMind Control Suite task as a Gymnasium environment.

    :param domain: the suite's domain (``"cartpole"``, ``"ball_in_cup"``, ...)
    :param task: the domain's task (``"swingup_sparse"``, ``"catch"``, ...)
    :param render_mode: Shimmy's render modes (``"rgb_array"``, ``"depth_array"``, ``"human"``, ``"multi_camera"``)
    :param task_kwargs: passed to ``dm_control.suite.load`` (``random`` is overridden by seeded resets)
    :param environment_kwargs: passed to ``dm_control.suite.load`` (for example ``{"time_limit": 10}``, in seconds)
    :param flatten: flatten the observation dictionary into one Box (``MlpPolicy``); ``False`` keeps Shimmy's Dict
    :return: the environment (``FlattenObservation(DmControlCompatibilityV0(...))`` when ``flatten``)
    :raises ValueError: an unknown domain or task
    :raises ImportError: dm-control or shimmy is missing
    """
    suite, compatibility = _import_dm_control()
    if (domain, task) not in suite.ALL_TASKS:
        raise ValueError(f"dm_control.suite has no task {domain}-{task}; its tasks: {sorted(suite.ALL_TASKS)}")
    dm_env = suite.load(domain, task, task_kwargs=task_kwargs, environment_kwargs=environment_kwargs)
    env: gym.Env = compatibility(dm_env, render_mode=render_mode)
    if flatten:
        env = gym.wrappers.FlattenObservation(env)
    return env


def register_envs(tasks: tuple[tuple[str, str], ...] = DMC_TASKS) -> list[str]:
    """
    Register ``dmc-<domain>-<task>-v0`` for each task (idempotent; imports neither dm_control nor shimmy).

    :return: the ids
    """
    ids = []
    for domain, task in tasks:
        env_id = dmc_id(domain, task)
        if env_id not in gym.registry:
            gym.register(env_id, entry_point=f"{__name__}:make_dmc", kwargs={"domain": domain, "task": task})
        ids.append(env_id)
    return ids


register_envs()
