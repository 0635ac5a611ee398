"""DQNMultiStep and QRDQNMultiStep: training, epsilon-greedy densities, equivalence with SB3, persistence."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch as th
from conftest import same_start
from sb3_contrib import QRDQN
from stable_baselines3 import DQN

from sb3_t4 import DQNMultiStep, QRDQNMultiStep
from sb3_t4.operators import T4, later_valid

ALGOS = (DQNMultiStep, QRDQNMultiStep)


def tiny(algo, **kwargs):
    defaults = dict(
        learning_starts=50,
        buffer_size=2_000,
        batch_size=16,
        policy_kwargs=dict(net_arch=[16]),
        seed=0,
        exploration_fraction=0.5,
        target_update_interval=50,
    )
    if algo is QRDQNMultiStep:
        defaults["policy_kwargs"] = dict(net_arch=[16], n_quantiles=7)
    defaults.update(kwargs)
    return algo("MlpPolicy", "CartPole-v1", **defaults)


@pytest.mark.parametrize("algo", ALGOS)
@pytest.mark.parametrize("operator", ["one_step", "nstep", "pql", "retrace", "t4"])
def test_every_operator_trains_saves_and_loads(algo, operator, tmp_path):
    model = tiny(algo, operator=operator)
    model.learn(250)
    values = model.logger.name_to_value
    assert 1.0 <= values["train/trace_length"] <= 5.0
    assert ("train/disagreement" in values) == (operator == "t4")
    model.save(tmp_path / "model")
    loaded = algo.load(tmp_path / "model")
    assert loaded.operator == operator and loaded.trace_operator.name == operator
    obs = np.array([[0.01, -0.02, 0.03, 0.0]], dtype=np.float32)
    assert loaded.predict(obs, deterministic=True)[0] == model.predict(obs, deterministic=True)[0]


@pytest.mark.parametrize("algo", ALGOS)
def test_log_probs_are_epsilon_greedy(algo):
    eps = 0.3
    model = tiny(algo, learning_starts=40, gradient_steps=0, exploration_initial_eps=eps, exploration_final_eps=eps)
    model.learn(200)
    buffer = model.replay_buffer
    np.testing.assert_allclose(buffer.log_probs[:40, 0], -math.log(2.0), rtol=1e-6)
    obs = th.as_tensor(buffer.observations[40:200, 0])
    with th.no_grad():
        greedy = model._online_greedy(obs).numpy()
    actions = buffer.actions[40:200, 0, 0]
    expected = np.log(eps / 2 + (1 - eps) * (actions == greedy))
    np.testing.assert_allclose(buffer.log_probs[40:200, 0], expected, rtol=1e-5)
    assert (actions != greedy).any() and (actions == greedy).any()


def test_dqn_retrace_cuts_at_non_greedy_actions():
    model = tiny(DQNMultiStep, operator="retrace", lambda_=0.8, learning_starts=0, gradient_steps=0)
    model.learn(300)
    data = model.replay_buffer.sample(64)
    result = model._multistep_target(data)
    with th.no_grad():
        greedy = model.q_net_target(data.observations.reshape(-1, 4)).argmax(dim=1).reshape(64, -1)
    later = later_valid(data.mask)
    expected = th.where(later & (data.actions[..., 0] == greedy), 0.8, 0.0)
    th.testing.assert_close(result.coefs, expected.float())


def test_qrdqn_quantiles_share_the_truncation_point():
    model = tiny(QRDQNMultiStep, operator="t4", operator_kwargs=dict(disagreement="coupling"), learning_starts=10_000)
    model.learn(300)
    data = model.replay_buffer.sample(32)
    th.manual_seed(3)
    result = model._multistep_target(data)
    targets = result.targets  # [B, N]
    th.manual_seed(3)
    uniform = th.rand(data.mask.shape)
    batch, horizon = data.mask.shape
    with th.no_grad():
        z = model.quantile_net_target(data.next_observations.reshape(batch * horizon, -1))  # [B*K, N, A]
        z_obs = model.quantile_net_target(data.observations.reshape(batch * horizon, -1))
    greedy_next = z.mean(dim=1).argmax(dim=1)
    greedy_obs = z_obs.mean(dim=1).argmax(dim=1)
    actions = data.actions.reshape(batch * horizon).long()
    log_pi = th.where(actions == greedy_obs, 0.0, -math.inf).reshape(batch, horizon)
    op = model.trace_operator
    for q in range(model.n_quantiles):
        next_values = z[th.arange(batch * horizon), q, greedy_next].reshape(batch, horizon)
        q_taken = z_obs[th.arange(batch * horizon), q, actions].reshape(batch, horizon)
        ref = op.compute(
            data.rewards, data.terminations, data.mask, next_values, q_taken, log_pi, data.log_probs, uniform=uniform
        )
        th.testing.assert_close(targets[:, q], ref.targets, rtol=1e-5, atol=1e-5)
        assert th.equal(ref.lengths, result.lengths)
    assert isinstance(op, T4) and (result.lengths > 1).any() and (result.lengths < data.mask.sum(dim=1)).any()


@pytest.mark.parametrize(
    ("ours_algo", "theirs_algo"),
    [(DQNMultiStep, DQN), (QRDQNMultiStep, QRDQN)],
)
@pytest.mark.parametrize(("operator", "n_steps"), [("one_step", 1), ("nstep", 5)])
def test_training_step_equals_sb3(ours_algo, theirs_algo, operator, n_steps):
    kwargs = dict(buffer_size=1_000, batch_size=16, seed=0, learning_starts=10_000)
    kwargs["policy_kwargs"] = dict(net_arch=[16], n_quantiles=7) if ours_algo is QRDQNMultiStep else dict(net_arch=[16])
    # SB3's default Adam on both sides (ours defaults to torch's fused Adam: the same update, other rounding)
    plain = dict(kwargs["policy_kwargs"], optimizer_kwargs=dict(fused=False))
    ours = ours_algo("MlpPolicy", "CartPole-v1", operator=operator, cap_length=n_steps, **dict(kwargs, policy_kwargs=plain))
    ours.learn(400)  # several episodes, no update
    theirs = theirs_algo("MlpPolicy", "CartPole-v1", n_steps=n_steps, **kwargs)
    same_start(ours, theirs)
    for model in (ours, theirs):
        np.random.seed(5)
        th.manual_seed(5)
        model.train(gradient_steps=3, batch_size=64)
    for p, q in zip(ours.policy.parameters(), theirs.policy.parameters(), strict=True):
        th.testing.assert_close(p, q, rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize("algo", ALGOS)
def test_bad_arguments(algo):
    with pytest.raises(ValueError, match="Unknown operator"):
        tiny(algo, operator="watkins")
    with pytest.raises(ValueError, match="n_steps=3"):
        tiny(algo, n_steps=3)
    with pytest.raises(ValueError, match=r"lambda_ must be in \[0, 1\]"):
        tiny(algo, lambda_=2.0)
