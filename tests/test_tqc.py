"""TQCMultiStep: equality with sb3-contrib's TQC, the per-atom target, densities, every operator, persistence, refusals."""

from __future__ import annotations

import math
from typing import Any

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from gymnasium import spaces
from sb3_contrib import TQC
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.logger import Logger
from stable_baselines3.common.noise import NormalActionNoise

from sb3_t4 import SequenceReplayBuffer, TQCMultiStep
from sb3_t4.operators import T4, later_valid

OPERATORS = ["one_step", "nstep", "pql", "retrace", "t4"]
TINY = dict(net_arch=[32], n_quantiles=5)  # 2 critics of 5 quantiles, 2 dropped per critic: 6 target atoms


class EndingEnv(gym.Env):
    """A point pushed along a line: terminated once ``|x| > 1``, truncated after 12 steps (both happen often)."""

    observation_space = spaces.Box(-2.0, 2.0, (2,), np.float32)
    action_space = spaces.Box(-1.0, 1.0, (1,), np.float32)

    def reset(self, *, seed: int | None = None, options: dict | None = None) -> tuple[np.ndarray, dict]:
        super().reset(seed=seed)
        self.x, self.t = float(self.np_random.uniform(-0.5, 0.5)), 0
        return self._obs(), {}

    def _obs(self) -> np.ndarray:
        return np.array([self.x, self.t / 12], dtype=np.float32)

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict]:
        self.x += 0.3 * float(np.clip(action, -1.0, 1.0)[0])
        self.t += 1
        terminated = abs(self.x) > 1.0
        return self._obs(), 1.0 - self.x**2, terminated, self.t >= 12 and not terminated, {}


def tiny(env: Any = None, **kwargs: Any) -> TQCMultiStep:
    defaults: dict[str, Any] = dict(learning_starts=50, buffer_size=1_000, batch_size=32, policy_kwargs=dict(TINY), seed=0)
    defaults.update(kwargs)
    return TQCMultiStep("MlpPolicy", EndingEnv() if env is None else env, **defaults)


def parameters(model) -> list[th.Tensor]:
    return [p.detach().clone() for p in model.policy.parameters()]


def filled(**kwargs: Any) -> TQCMultiStep:
    """A model whose buffer holds 300 warm-up transitions (episode ends of both kinds), without any update."""
    model = tiny(learning_starts=10_000, **kwargs)
    model.set_logger(Logger(folder=None, output_formats=[]))
    model.learn(300)
    buffer = model.replay_buffer
    assert model._n_updates == 0 and buffer.timeouts[:300].sum() > 0 and (buffer.dones * (1 - buffer.timeouts))[:300].sum() > 0
    return model


# ---------------------------------------------------------------------------------- equality with sb3-contrib's TQC


@pytest.mark.parametrize(("operator", "n_steps"), [("one_step", 1), ("nstep", 3)])
def test_learning_equals_sb3_contrib_tqc(operator, n_steps):
    """
    The same seed and 60 updates over terminations and truncations: ``one_step`` gives TQC's weights, ``nstep`` with
    ``cap_length=n`` those of TQC's own ``n_steps=n`` (sb3-contrib's default Adam on both sides; ours defaults to
    torch's fused Adam, the same update with other rounding).
    """
    common = dict(learning_starts=100, buffer_size=1_000, batch_size=32, seed=0)
    ours = TQCMultiStep(
        "MlpPolicy",
        EndingEnv(),
        operator=operator,
        cap_length=n_steps,
        policy_kwargs=dict(TINY, optimizer_kwargs=dict(fused=False)),
        **common,
    )
    ours.learn(160)  # one model after the other: both draw from the global random generators their seed set
    theirs = TQC("MlpPolicy", EndingEnv(), n_steps=n_steps, policy_kwargs=dict(TINY), **common)
    theirs.learn(160)
    assert ours._n_updates == theirs._n_updates == 60
    np.testing.assert_array_equal(ours.replay_buffer.actions, theirs.replay_buffer.actions)
    for p_ours, p_theirs in zip(parameters(ours), parameters(theirs), strict=True):
        th.testing.assert_close(p_ours, p_theirs, rtol=1e-5, atol=1e-6)
    assert 1.0 <= ours.logger.name_to_value["train/trace_length"] <= n_steps


# ---------------------------------------------------------------------------------- the per-atom target


def _atoms(model: TQCMultiStep, observations: th.Tensor, actions: th.Tensor) -> th.Tensor:
    quantiles = model.critic_target(observations, actions)  # [n, n_critics, n_quantiles]
    kept = model.critic.quantiles_total - model.top_quantiles_to_drop_per_net * model.critic.n_critics
    return th.sort(quantiles.reshape(quantiles.shape[0], -1)).values[:, :kept]


@pytest.mark.parametrize("operator", ["nstep", "pql", "retrace", "t4"])
def test_target_is_the_operator_applied_atom_by_atom(operator):
    """
    The actor made deterministic (``log std = -20``) and ``alpha = 0``: ``V(s)`` is the sorted, truncated atoms at
    ``(s, tanh(mean(s)))``, ``Q`` those at the stored action, and the target is the operator on the ``[B, K, N]``
    inputs of every row (T4's paper proxy is then 1, so that its traces reach the end of every segment).
    """
    model = filled(operator=operator, cap_length=4)
    model.actor.log_std.weight.data.zero_()
    model.actor.log_std.bias.data.fill_(-20.0)
    data = model.replay_buffer.sample(64)
    result = model._multistep_target(data, th.zeros(1))
    batch, k = data.mask.shape
    with th.no_grad():
        obs, next_obs = data.observations.reshape(batch * k, -1), data.next_observations.reshape(batch * k, -1)
        actions = data.actions.reshape(batch * k, -1)
        next_values = _atoms(model, next_obs, model.actor(next_obs, deterministic=True)).reshape(batch, k, -1)
        q_taken = _atoms(model, obs, actions).reshape(batch, k, -1)
        mean, log_std, _ = model.actor.get_action_dist_params(obs)
        log_pi = model.actor.action_dist.proba_distribution(mean, log_std).log_prob(actions).reshape(batch, k)
        full = model.trace_operator.compute(
            data.rewards, data.terminations, data.mask, next_values, q_taken, log_pi, data.log_probs
        )
    assert result.targets.shape == (batch, model.n_target_atoms) == (batch, 6)
    th.testing.assert_close(result.targets, full.targets, rtol=1e-5, atol=1e-5)
    assert th.equal(result.lengths, full.lengths)
    if operator == "t4":
        assert th.equal(result.lengths, data.mask.sum(dim=1).long())
    lengths = data.mask.sum(dim=1)
    assert (lengths < k).any() and (lengths == k).any()  # segments cut by episode ends are in the batch


def test_traces_and_disagreement_depend_on_the_policies_only():
    """T4's draws, traces and p from the same random numbers, before and after the target critics change."""
    model = tiny(operator="t4", learning_starts=50)
    model.learn(200)
    data = model.replay_buffer.sample(64)
    ent_coef = th.tensor([0.2])
    th.manual_seed(3)
    before = model._multistep_target(data, ent_coef)
    with th.no_grad():
        for parameter in model.critic_target.parameters():
            parameter.mul_(1.5)
    th.manual_seed(3)
    after = model._multistep_target(data, ent_coef)
    assert th.equal(before.coefs, after.coefs) and th.equal(before.disagreement_probs, after.disagreement_probs)
    assert th.equal(before.lengths, after.lengths) and not th.allclose(before.targets, after.targets)
    later = later_valid(data.mask)
    assert 0.0 < before.disagreement_probs[later].mean() < 1.0


# ---------------------------------------------------------------------------------- training with every operator


@pytest.mark.parametrize("operator", OPERATORS)
def test_every_operator_trains_without_nan_over_episode_ends(operator):
    model = tiny(operator=operator)
    model.learn(200)
    buffer = model.replay_buffer
    assert buffer.timeouts[:200].sum() > 0 and (buffer.dones * (1 - buffer.timeouts))[:200].sum() > 0
    values = model.logger.name_to_value
    assert model._n_updates == 150 and all(th.isfinite(p).all() for p in model.policy.parameters())
    assert math.isfinite(values["train/critic_loss"]) and math.isfinite(values["train/actor_loss"])
    assert 1.0 <= values["train/trace_length"] <= model.cap_length
    assert ("train/disagreement" in values) == (operator == "t4")
    if operator in ("retrace", "t4"):
        assert np.isfinite(buffer.log_probs[:200]).all()


def test_several_envs_train_freq_and_gradient_steps():
    model = tiny(env=make_vec_env(EndingEnv, n_envs=2, seed=0), operator="t4", train_freq=4, gradient_steps=3)
    model.learn(200)
    buffer = model.replay_buffer
    assert buffer.log_probs.shape == (buffer.buffer_size, 2) and np.isfinite(buffer.log_probs[: buffer.pos]).all()
    assert model._n_updates == 3 * len([t for t in range(8, 201, 8) if t > 50])


# ---------------------------------------------------------------------------------- behaviour densities


def test_log_beta_is_the_actor_density_of_the_stored_action():
    model = tiny(operator="retrace", learning_starts=30, gradient_steps=0)
    model.learn(150)
    buffer = model.replay_buffer
    np.testing.assert_allclose(buffer.log_probs[:30, 0], -math.log(2.0), rtol=1e-6)  # uniform warm-up
    obs, actions = th.as_tensor(buffer.observations[30:150, 0]), th.as_tensor(buffer.actions[30:150, 0])
    with th.no_grad():
        mean, log_std, _ = model.actor.get_action_dist_params(obs)
        expected = model.actor.action_dist.proba_distribution(mean, log_std).log_prob(actions)
    np.testing.assert_allclose(buffer.log_probs[30:150, 0], expected.numpy(), rtol=1e-4, atol=1e-4)


def test_retrace_traces_are_lambda_when_pi_is_beta():
    """Without an update the current actor is the behaviour: ``min(1, pi / beta) = 1`` at every step."""
    model = tiny(operator="retrace", learning_starts=0, gradient_steps=0, lambda_=0.6)
    model.learn(150)
    data = model.replay_buffer.sample(64)
    result = model._multistep_target(data, th.tensor([0.1]))
    later = later_valid(data.mask)
    th.testing.assert_close(result.coefs[later], th.full_like(result.coefs[later], 0.6), rtol=1e-3, atol=1e-3)


def test_refuses_what_has_no_behaviour_density():
    noise = NormalActionNoise(np.zeros(1), np.ones(1))
    with pytest.raises(ValueError, match="reads policy densities, which gSDE's correlated exploration does not provide"):
        tiny(operator="t4", use_sde=True)
    with pytest.raises(ValueError, match=r"unknown for TQC with extra action noise .* use action_noise=None"):
        tiny(operator="retrace", action_noise=noise)
    with pytest.raises(ValueError, match=r"n_steps=3.*operator='nstep' with cap_length=3"):
        tiny(operator="t4", n_steps=3)
    # the operators that read no density accept both
    tiny(operator="nstep", use_sde=True).learn(60)
    tiny(operator="pql", action_noise=noise).learn(60)


# ---------------------------------------------------------------------------------- persistence


def test_save_load_and_train_on_with_the_replay_buffer(tmp_path):
    model = tiny(operator="t4", cap_length=3, lambda_=0.5, operator_kwargs=dict(disagreement="coupling"))
    model.learn(150)
    model.save(tmp_path / "model")
    model.save_replay_buffer(tmp_path / "buffer")

    loaded = TQCMultiStep.load(tmp_path / "model", env=EndingEnv())
    assert (loaded.cap_length, loaded.lambda_, loaded.operator, loaded.top_quantiles_to_drop_per_net) == (3, 0.5, "t4", 2)
    assert isinstance(loaded.trace_operator, T4) and loaded.trace_operator.disagreement == "coupling"
    assert loaded.critic.n_quantiles == 5 and loaded.n_target_atoms == 6
    obs = np.array([0.3, 0.5], dtype=np.float32)
    np.testing.assert_allclose(loaded.predict(obs, deterministic=True)[0], model.predict(obs, deterministic=True)[0])
    for p, q in zip(loaded.policy.parameters(), model.policy.parameters(), strict=True):
        assert th.equal(p, q)
    loaded.load_replay_buffer(tmp_path / "buffer")
    src, dst = model.replay_buffer, loaded.replay_buffer
    assert isinstance(dst, SequenceReplayBuffer) and dst.segment_length == 3 and (dst.pos, dst.full) == (src.pos, src.full)
    np.testing.assert_array_equal(dst.log_probs, src.log_probs)
    loaded.learn(60, reset_num_timesteps=False)
    assert loaded.num_timesteps == 210 and loaded._n_updates == model._n_updates + 60
    assert all(th.isfinite(p).all() for p in loaded.policy.parameters())


def test_seeded_runs_are_identical():
    runs = []
    for _ in range(2):
        model = tiny(operator="t4", seed=7)
        model.learn(120)
        runs.append((parameters(model), model.replay_buffer.log_probs.copy()))
    for p, q in zip(runs[0][0], runs[1][0], strict=True):
        assert th.equal(p, q)
    np.testing.assert_array_equal(runs[0][1], runs[1][1])


def test_rl_zoo_parallel_training_trains_a_copy_of_the_model():
    from rl_zoo3.callbacks import ParallelTrainCallback

    model = tiny(operator="retrace")
    model.set_logger(Logger(folder=None, output_formats=[]))
    callback = ParallelTrainCallback(gradient_steps=5)
    callback.init_callback(model)
    assert callback.model_class is TQCMultiStep and type(callback._model) is TQCMultiStep
