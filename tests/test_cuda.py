"""
Every backbone with every operator on ``device="cuda"``: a few updates, tensors where they belong, save and load.
Skipped on machines without CUDA.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from conftest import multistep_target
from gymnasium import spaces
from stable_baselines3.common.noise import NormalActionNoise

from sb3_t4 import DictObs, DQNMultiStep, QRDQNMultiStep, SACMultiStep, TD3MultiStep, TQCMultiStep
from sb3_t4.algorithms.base import random_state

pytestmark = pytest.mark.skipif(not th.cuda.is_available(), reason="needs a CUDA device")

OPERATORS = ["one_step", "nstep", "pql", "retrace", "t4"]
BACKBONES = [
    (SACMultiStep, "Pendulum-v1"),
    (TD3MultiStep, "Pendulum-v1"),
    (DQNMultiStep, "CartPole-v1"),
    (QRDQNMultiStep, "CartPole-v1"),
    (TQCMultiStep, "Pendulum-v1"),
]


def cuda_model(algo, env: Any, operator: str, policy: str = "MlpPolicy", **kwargs: Any):
    defaults: dict[str, Any] = dict(learning_starts=30, buffer_size=500, batch_size=16, seed=0, device="cuda")
    quantiles = algo in (QRDQNMultiStep, TQCMultiStep)
    defaults["policy_kwargs"] = dict(net_arch=[16], n_quantiles=5) if quantiles else dict(net_arch=[16])
    if algo is TD3MultiStep:
        defaults["action_noise"] = NormalActionNoise(np.zeros(1), 0.3 * np.ones(1))
    if algo in (DQNMultiStep, QRDQNMultiStep):
        defaults.update(train_freq=2, target_update_interval=20)
    defaults.update(kwargs)
    return algo(policy, env, operator=operator, **defaults)


@pytest.mark.parametrize(("algo", "env_id"), BACKBONES)
@pytest.mark.parametrize("operator", OPERATORS)
def test_updates_on_cuda(algo, env_id, operator, tmp_path):
    model = cuda_model(algo, env_id, operator)
    assert model.device.type == "cuda" and model.replay_buffer.device.type == "cuda"
    model.learn(90)
    assert model._n_updates > 0 and 1.0 <= model.logger.name_to_value["train/trace_length"] <= model.cap_length
    assert all(p.is_cuda and th.isfinite(p).all() for p in model.policy.parameters())
    if operator in ("retrace", "t4"):
        assert np.isfinite(model.replay_buffer.log_probs[:90]).all()  # collected on the GPU, stored on the host
    data = model.replay_buffer.sample(8)
    assert all(tensor.is_cuda for tensor in data)
    result = multistep_target(model, data, th.ones(1, device="cuda") if algo in (SACMultiStep, TQCMultiStep) else None)
    assert result.targets.is_cuda and th.isfinite(result.targets).all()

    state = random_state(model)
    assert state["cuda"] is not None and len(state["cuda"]) == th.cuda.device_count()
    model.save(tmp_path / "model")
    loaded = algo.load(tmp_path / "model", env=gym.make(env_id), device="cuda")
    assert all(p.is_cuda for p in loaded.policy.parameters())
    loaded.learn(20, reset_num_timesteps=False)


class CudaDictEnv(gym.Env):
    observation_space = spaces.Dict(
        {"position": spaces.Box(-5.0, 5.0, (2,), np.float32), "time": spaces.Box(0.0, 1.0, (1,), np.float32)}
    )
    action_space = spaces.Box(-1.0, 1.0, (1,), np.float32)

    def reset(self, *, seed: int | None = None, options: dict | None = None) -> tuple[dict, dict]:
        super().reset(seed=seed)
        self.x, self.t = self.np_random.uniform(-1.0, 1.0, 2), 0
        return self._obs(), {}

    def _obs(self) -> dict[str, np.ndarray]:
        return {"position": self.x.astype(np.float32), "time": np.array([self.t / 20], np.float32)}

    def step(self, action: np.ndarray) -> tuple[dict, float, bool, bool, dict]:
        self.x = self.x + 0.1 * float(np.clip(action, -1.0, 1.0)[0])
        self.t += 1
        return self._obs(), float(-np.sum(self.x**2)), False, self.t >= 20, {}


@pytest.mark.parametrize("algo", [SACMultiStep, TD3MultiStep, TQCMultiStep])
def test_dict_observations_on_cuda(algo):
    model = cuda_model(algo, CudaDictEnv(), "t4", policy="MultiInputPolicy")
    model.learn(80)
    data = model.replay_buffer.sample(8)
    assert isinstance(data.observations, DictObs) and all(tensor.is_cuda for tensor in data.observations.values())
    assert model._n_updates > 0 and all(p.is_cuda for p in model.policy.parameters())
