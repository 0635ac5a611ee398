"""
Reference scores for min-max normalisation, ``(score - random) / (expert - random)``.

- MuJoCo: the paper's Table 4 (Appendix D.1). Hopper, HalfCheetah, Walker2d and Ant are D4RL's reference scores,
  which D4RL set on the **-v2** tasks (mujoco-py); we apply them unchanged to the -v5 tasks that we run. Humanoid
  is not in D4RL: Table 4's Humanoid row (random 78.85, expert 9024.95) follows Minari, as Appendix D.1 states, and
  is the one used here.
- Tasks outside Table 4: the random score is *measured* (a uniform-random policy, :func:`measure_random`), and the
  expert score is stated: Pendulum-v1 uses RL Zoo's benchmark of its SAC agent (``benchmark.md``: -156.995 +- 88.714
  over 750 episodes, 20k training steps); InvertedPendulum-v5 uses its maximum return, 1000 (reward 1 per step,
  episodes truncated at 1000 steps; RL Zoo's benchmark has no SAC InvertedPendulum entry).
- DeepMind Control (``dmc-<domain>-<task>-v0`` of :mod:`sb3_t4.envs`): the random score is measured, and the expert score
  is the maximum return, 1000 (the suite's rewards lie in [0, 1] per step and its episodes last 1000 steps). It is an
  upper bound that no policy reaches on swingup_sparse or catch, whose first steps (the swing-up, the ball's fall)
  earn nothing, so a normalised score near 0.8-0.9 is already close to optimal there.

Separately, :data:`PUBLISHED` holds scores that others published for a task, drawn as reference lines on the learning
curves (not used in any normalisation): RL Zoo's ``benchmark.md`` ("Performance of trained agents": one trained agent
per algorithm and task, its deterministic policy evaluated for about 150k steps).
"""

from __future__ import annotations

import dataclasses

import numpy as np

__all__ = [
    "PUBLISHED",
    "REFERENCES",
    "Published",
    "Reference",
    "measure_random",
    "normalise",
    "published_for",
    "reference_for",
]


@dataclasses.dataclass(frozen=True)
class Reference:
    """Random and expert returns of a task, and where each comes from."""

    random: float | None
    expert: float
    random_source: str
    expert_source: str


_D4RL = "D4RL (set on the -v2 task), via the paper's Table 4"
_MINARI = "Minari, via the paper's Table 4 (D4RL has no Humanoid)"

#: Task family (the id without its version) -> reference. ``random=None``: measured at analysis time.
REFERENCES: dict[str, Reference] = {
    "Hopper": Reference(-20.27, 3234.3, _D4RL, _D4RL),
    "HalfCheetah": Reference(-280.18, 12135.0, _D4RL, _D4RL),
    "Walker2d": Reference(1.63, 4592.3, _D4RL, _D4RL),
    "Ant": Reference(-325.6, 3879.7, _D4RL, _D4RL),
    "Humanoid": Reference(78.85, 9024.95, _MINARI, _MINARI),
    "Pendulum": Reference(
        None, -156.995, "measured: uniform-random policy", "RL Zoo benchmark.md, SAC Pendulum-v1 (-156.995 +- 88.714)"
    ),
    "InvertedPendulum": Reference(None, 1000.0, "measured: uniform-random policy", "maximum return (1000 steps x reward 1)"),
}
_DMC_MAX = "maximum return of the DeepMind Control Suite (1000 steps x reward at most 1)"
for _task in ("cartpole-swingup_sparse", "ball_in_cup-catch"):
    REFERENCES[f"dmc-{_task}"] = Reference(None, 1000.0, "measured: uniform-random policy", _DMC_MAX)


@dataclasses.dataclass(frozen=True)
class Published:
    """A published mean return of one algorithm on one version of a task, after ``steps`` training steps."""

    publisher: str
    algo: str
    env_id: str
    mean: float
    std: float
    steps: int
    source: str

    @property
    def label(self) -> str:
        return f"{self.publisher} {self.algo} ({self.env_id}, {self.steps / 1e6:g}M steps)"


_ZOO_BENCHMARK = "RL Zoo benchmark.md, trained agents (DLR-RM/rl-baselines3-zoo commit 0088472)"

#: Task family -> published scores, drawn as reference lines on that task's learning curves.
PUBLISHED: dict[str, tuple[Published, ...]] = {
    "Walker2d": (
        Published("RL Zoo", "sac", "Walker2d-v3", 3863.203, 254.347, 1_000_000, _ZOO_BENCHMARK),
        Published("RL Zoo", "tqc", "Walker2d-v3", 4380.720, 500.489, 1_000_000, _ZOO_BENCHMARK),
    ),
}


def family(env_id: str) -> str:
    """``"Hopper-v5"`` -> ``"Hopper"``."""
    return env_id.rsplit("-v", 1)[0]


def reference_for(env_id: str) -> Reference | None:
    return REFERENCES.get(family(env_id))


def published_for(env_id: str) -> tuple[Published, ...]:
    """The published scores of ``env_id``'s task family, any version (each says its own)."""
    return PUBLISHED.get(family(env_id), ())


def measure_random(env_id: str, episodes: int = 100, seed: int = 0) -> tuple[float, float]:
    """Mean and standard deviation of the return of a uniform-random policy over ``episodes`` episodes."""
    import gymnasium as gym

    import sb3_t4.envs  # noqa: F401  (registers the DeepMind Control ids)

    env = gym.make(env_id)
    env.action_space.seed(seed)
    returns = []
    for episode in range(episodes):
        env.reset(seed=seed + episode)
        total, done = 0.0, False
        while not done:
            _, reward, terminated, truncated, _ = env.step(env.action_space.sample())
            total += float(reward)
            done = terminated or truncated
        returns.append(total)
    env.close()
    return float(np.mean(returns)), float(np.std(returns))


def normalise(scores: np.ndarray | float, random: float, expert: float) -> np.ndarray:
    """Min-max normalisation: 0 at the random score, 1 at the expert score."""
    return (np.asarray(scores, dtype=float) - random) / (expert - random)
