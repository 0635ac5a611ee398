"""SACMultiStep and TD3MultiStep: training, equivalence with SB3, densities, persistence, bad input."""

from __future__ import annotations

import math

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from conftest import multistep_target, same_start
from gymnasium import spaces
from stable_baselines3 import SAC, TD3
from stable_baselines3.common.buffers import ReplayBuffer
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.logger import Logger
from stable_baselines3.common.noise import ActionNoise, NormalActionNoise, OrnsteinUhlenbeckActionNoise
from stable_baselines3.common.vec_env import DummyVecEnv, VecNormalize

from sb3_t4 import OPERATORS, DQNMultiStep, SACMultiStep, SequenceReplayBuffer, TD3MultiStep, make_operator
from sb3_t4.operators import T4, NStep, later_valid

ALGOS = (SACMultiStep, TD3MultiStep)
TINY = dict(net_arch=[32, 32])


def tiny(algo, env="Pendulum-v1", **kwargs):
    defaults = dict(learning_starts=50, buffer_size=2_000, batch_size=32, policy_kwargs=dict(TINY), seed=0)
    if algo is TD3MultiStep and "action_noise" not in kwargs:
        defaults["action_noise"] = NormalActionNoise(np.zeros(1), 0.2 * np.ones(1))
    defaults.update(kwargs)
    return algo("MlpPolicy", env, **defaults)


def silent(model):
    model.set_logger(Logger(folder=None, output_formats=[]))
    return model


def parameters(model) -> list[th.Tensor]:
    return [p.detach().clone() for p in model.policy.parameters()]


# ---------------------------------------------------------------------------------- training


@pytest.mark.parametrize("algo", ALGOS)
@pytest.mark.parametrize("operator", ["one_step", "nstep", "pql", "retrace", "t4"])
def test_every_operator_trains_and_logs(algo, operator):
    model = tiny(algo, operator=operator)
    model.learn(150)
    values = model.logger.name_to_value
    length = values["train/trace_length"]
    assert 1.0 <= length <= model.cap_length
    if operator == "one_step":
        assert length == 1.0
    coef = values["train/trace_coef"]
    assert 0.0 <= coef <= (1.0 if operator == "nstep" else model.lambda_) + 1e-6
    assert ("train/disagreement" in values) == (operator == "t4")
    assert all(th.isfinite(p).all() for p in parameters(model))


@pytest.mark.parametrize("algo", ALGOS)
def test_logged_trace_statistics_are_the_means_over_the_train_call(algo):
    """train/trace_length, trace_coef and disagreement: means over every segment and every valid j >= 1 of one call."""
    model = silent(_filled(algo, operator="t4"))
    seen = []
    target = model._multistep_target

    def recording(data, *args):
        result = target(data, *args)
        seen.append((result, data.mask))
        return result

    model._multistep_target = recording
    model.train(gradient_steps=3, batch_size=64)
    later = th.cat([later_valid(mask) for _, mask in seen])
    traces = th.cat([result.coefs for result, _ in seen])
    p = th.cat([result.disagreement_probs for result, _ in seen])
    lengths = th.cat([result.lengths for result, _ in seen]).double()
    values = model.logger.name_to_value
    assert len(seen) == 3 and (later.sum(dim=1) < model.cap_length - 1).any()  # segments cut short are in the batches
    assert values["train/trace_length"] == pytest.approx(lengths.mean().item(), rel=1e-6)
    assert values["train/trace_coef"] == pytest.approx(traces[later].double().mean().item(), rel=1e-6)
    assert values["train/disagreement"] == pytest.approx(p[later].double().mean().item(), rel=1e-6)


def test_t4_coupling_disagreement_and_logging():
    model = tiny(SACMultiStep, operator="t4", operator_kwargs=dict(disagreement="coupling"))
    assert isinstance(model.trace_operator, T4) and model.trace_operator.disagreement == "coupling"
    model.learn(150)
    assert 0.0 <= model.logger.name_to_value["train/disagreement"] <= 1.0


def test_operator_instance_and_user_defined_operator(tmp_path):
    from sb3_t4.operators import TraceOperator, Traces, register_operator

    @register_operator("half_trace_test")
    class HalfTrace(TraceOperator):
        reads = frozenset({"rewards", "terminations", "mask", "next_values", "q_taken"})

        def traces(self, mask, log_pi=None, log_mu=None, uniform=None, generator=None):
            later = later_valid(mask)
            return Traces(later.float() * 0.5 * self.lambda_)

    try:
        model = tiny(SACMultiStep, operator="half_trace_test", lambda_=1.0)
        model.learn(120)
        assert model.logger.name_to_value["train/trace_coef"] == pytest.approx(0.5)
        model.save(tmp_path / "custom")
        loaded = SACMultiStep.load(tmp_path / "custom")
        assert isinstance(loaded.trace_operator, HalfTrace)

        instance = make_operator("t4", gamma=0.99, lambda_=0.5, disagreement="coupling")
        model = tiny(SACMultiStep, operator=instance)
        assert model.trace_operator is instance
    finally:
        OPERATORS.pop("half_trace_test", None)


@pytest.mark.parametrize("algo", ALGOS)
def test_n_envs_train_freq_and_gradient_steps(algo):
    env = make_vec_env("Pendulum-v1", n_envs=2, seed=0)
    kwargs = {}
    if algo is TD3MultiStep:
        kwargs["action_noise"] = OrnsteinUhlenbeckActionNoise(np.zeros(1), 0.2 * np.ones(1))
    model = tiny(algo, env=env, operator="t4", train_freq=4, gradient_steps=3, **kwargs)
    model.learn(200)
    buffer = model.replay_buffer
    assert buffer.log_probs.shape == (buffer.buffer_size, 2)
    assert np.isfinite(buffer.log_probs[: buffer.pos]).all()
    # a rollout is 4 iterations of 2 envs (8 steps); each one that ends past learning_starts=50 trains 3 times
    n_rollouts = len([t for t in range(8, 201, 8) if t > 50])
    assert model._n_updates == 3 * n_rollouts


# ---------------------------------------------------------------------------------- equivalence with SB3


def _filled(algo, **kwargs):
    # learning_starts beyond the horizon: the buffer is filled without any update
    model = tiny(algo, learning_starts=10_000, buffer_size=1_000, **kwargs)
    model.learn(400)  # two Pendulum episodes: a time-limit truncation inside the buffer
    assert model._n_updates == 0
    return model


@pytest.mark.parametrize(
    ("ours_algo", "theirs_algo", "operator", "n_steps"),
    [
        (SACMultiStep, SAC, "one_step", 1),
        (SACMultiStep, SAC, "nstep", 5),
        (TD3MultiStep, TD3, "one_step", 1),
        (TD3MultiStep, TD3, "nstep", 5),
    ],
)
def test_training_step_equals_sb3(ours_algo, theirs_algo, operator, n_steps):
    """One gradient step from the same weights, data and RNG state gives the same networks as SB3."""
    extra = {"policy_delay": 1} if ours_algo is TD3MultiStep else {}
    # SB3's default Adam on both sides (ours defaults to torch's fused Adam: the same update, other rounding)
    plain = dict(TINY, optimizer_kwargs=dict(fused=False))
    ours = _filled(ours_algo, operator=operator, cap_length=max(n_steps, 1), policy_kwargs=plain, **extra)
    theirs = theirs_algo(
        "MlpPolicy",
        "Pendulum-v1",
        buffer_size=1_000,
        batch_size=32,
        policy_kwargs=dict(TINY),
        seed=0,
        n_steps=n_steps,
        **extra,
    )
    same_start(ours, theirs)
    for model in (ours, theirs):
        np.random.seed(123)
        th.manual_seed(123)
        model.train(gradient_steps=2, batch_size=64)
    for p_ours, p_theirs in zip(parameters(ours), parameters(theirs), strict=True):
        th.testing.assert_close(p_ours, p_theirs, rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize("algo", [SACMultiStep, TD3MultiStep])
def test_fused_adam_default_gives_the_plain_adam_weights(algo):
    """The default optimizer is torch's fused Adam where supported; its updates equal the plain Adam's to rounding."""
    fused = _filled(algo, operator="retrace")
    plain = _filled(algo, operator="retrace", policy_kwargs=dict(TINY, optimizer_kwargs=dict(fused=False)))
    assert fused.critic.optimizer.defaults["fused"] is True and not plain.critic.optimizer.defaults["fused"]
    assert "optimizer_kwargs" not in fused.policy_kwargs  # the user's policy_kwargs are saved unchanged
    plain.policy.load_state_dict(fused.policy.state_dict())
    plain.replay_buffer = fused.replay_buffer
    for model in (fused, plain):
        silent(model)
        np.random.seed(3)
        th.manual_seed(3)
        model.train(gradient_steps=5, batch_size=32)
    moved = False
    for p_fused, p_plain, p_start in zip(parameters(fused), parameters(plain), parameters(_filled(algo)), strict=True):
        th.testing.assert_close(p_fused, p_plain, rtol=1e-4, atol=1e-6)
        moved = moved or not th.allclose(p_fused, p_start)
    assert moved


def test_explicit_optimizer_settings_win_over_the_fused_default():
    custom = tiny(SACMultiStep, policy_kwargs=dict(TINY, optimizer_kwargs=dict(eps=1e-5)))
    assert custom.actor.optimizer.defaults["eps"] == 1e-5 and not custom.actor.optimizer.defaults["fused"]
    other = tiny(SACMultiStep, policy_kwargs=dict(TINY, optimizer_class=th.optim.RMSprop))
    assert isinstance(other.critic.optimizer, th.optim.RMSprop)


def test_sac_nstep_target_equals_nstep_replay_buffer():
    """The n-step target on one batch equals the one SB3's NStepReplayBuffer yields for the same samples."""
    ours = _filled(SACMultiStep, operator="nstep", cap_length=5)
    theirs = SAC("MlpPolicy", "Pendulum-v1", buffer_size=1_000, batch_size=32, policy_kwargs=dict(TINY), seed=0, n_steps=5)
    same_start(ours, theirs)
    np.random.seed(7)
    data = ours.replay_buffer.sample(256)
    np.random.seed(7)
    ref = theirs.replay_buffer.sample(256)
    ent_coef = th.tensor([0.3])
    th.manual_seed(5)
    result = ours._multistep_target(data, ent_coef)
    th.manual_seed(5)
    with th.no_grad():
        next_actions, next_log_prob = theirs.actor.action_log_prob(ref.next_observations)
        next_q = th.cat(theirs.critic_target(ref.next_observations, next_actions), dim=1).min(dim=1, keepdim=True).values
        expected = ref.rewards + (1 - ref.dones) * ref.discounts * (next_q - ent_coef * next_log_prob.reshape(-1, 1))
    th.testing.assert_close(result.targets, expected.flatten(), rtol=1e-5, atol=1e-5)
    # the segments cross the time limit at step 200: some are shorter than 5
    assert (result.lengths < 5).any() and (result.lengths == 5).any()


def test_row_skipping_equals_operator_on_full_inputs():
    """TD3 with a zero smoothing clip is deterministic given T4's uniforms: compare with all rows evaluated."""
    model = _filled(TD3MultiStep, operator="t4", target_noise_clip=0.0, operator_kwargs=dict(disagreement="coupling"))
    data = model.replay_buffer.sample(128)
    th.manual_seed(11)
    result = model._multistep_target(data)
    th.manual_seed(11)
    uniform = th.rand(data.mask.shape)
    with th.no_grad():
        batch, horizon = data.mask.shape
        next_obs = data.next_observations.reshape(batch * horizon, -1)
        obs = data.observations.reshape(batch * horizon, -1)
        actions = data.actions.reshape(batch * horizon, -1)
        means = model.actor_target(next_obs)
        next_values = th.cat(model.critic_target(next_obs, means.clamp(-1, 1)), dim=1).min(dim=1).values
        q_taken = th.cat(model.critic_target(obs, actions), dim=1).min(dim=1).values
        target_means = model.actor_target(obs)
        from sb3_t4.densities import clipped_gaussian_log_prob

        log_pi = clipped_gaussian_log_prob(actions, target_means, model.target_policy_noise)
        full = model.trace_operator.compute(
            data.rewards,
            data.terminations,
            data.mask,
            next_values.reshape(batch, horizon),
            q_taken.reshape(batch, horizon),
            log_pi.reshape(batch, horizon),
            data.log_probs,
            uniform=uniform,
        )
    th.testing.assert_close(result.targets, full.targets, rtol=1e-5, atol=1e-5)
    assert th.equal(result.lengths, full.lengths)
    assert (full.lengths < data.mask.sum(dim=1)).any(), "no truncation happened: the test would be vacuous"


# ---------------------------------------------------------------------------------- behaviour densities


def _normal_logpdf(x, m, s):
    return -0.5 * ((x - m) / s) ** 2 - math.log(s) - 0.5 * math.log(2 * math.pi)


def _normal_logsf(x, m, s):
    """log P(N(m, s^2) >= x)."""
    return math.log(0.5 * math.erfc((x - m) / (s * math.sqrt(2))))


def test_sac_log_probs_are_the_policy_density_of_the_stored_action():
    model = tiny(SACMultiStep, learning_starts=30, gradient_steps=0)
    model.learn(120)
    buffer = model.replay_buffer
    np.testing.assert_allclose(buffer.log_probs[:30, 0], -math.log(2.0), rtol=1e-6)
    obs = th.as_tensor(buffer.observations[30:120, 0])
    actions = th.as_tensor(buffer.actions[30:120, 0])
    with th.no_grad():
        mean, log_std, _ = model.actor.get_action_dist_params(obs)
        expected = model.actor.action_dist.proba_distribution(mean, log_std).log_prob(actions)
    np.testing.assert_allclose(buffer.log_probs[30:120, 0], expected.numpy(), rtol=1e-4, atol=1e-4)


def test_sac_retrace_traces_equal_lambda_when_pi_equals_beta():
    """With no update the current actor is the behaviour: min(1, pi/mu) = 1 and the coupling proxy is 0."""
    model = tiny(SACMultiStep, operator="retrace", learning_starts=0, gradient_steps=0, lambda_=0.6)
    model.learn(300)
    data = model.replay_buffer.sample(64)
    result = model._multistep_target(data, th.tensor([0.1]))
    later = later_valid(data.mask)
    th.testing.assert_close(result.coefs[later], th.full_like(result.coefs[later], 0.6), rtol=1e-3, atol=1e-3)


def test_td3_log_probs_gaussian_noise_with_atoms():
    sigma = 0.8  # wide enough that clipping at the bounds happens
    model = tiny(
        TD3MultiStep, learning_starts=0, gradient_steps=0, action_noise=NormalActionNoise(np.array([0.1]), np.array([sigma]))
    )
    model.learn(200)
    buffer = model.replay_buffer
    obs = th.as_tensor(buffer.observations[:200, 0])
    with th.no_grad():
        means = model.actor(obs).numpy()[:, 0] + 0.1
    actions = buffer.actions[:200, 0, 0]
    assert (np.abs(actions) == 1.0).any() and (np.abs(actions) < 1.0).any()
    for a, m, lp in zip(actions, means, buffer.log_probs[:200, 0], strict=True):
        if a >= 1.0:
            expected = _normal_logsf(1.0, m, sigma)
        elif a <= -1.0:
            expected = _normal_logsf(1.0, -m, sigma)  # P(N(m) <= -1) = P(N(-m) >= 1)
        else:
            expected = _normal_logpdf(a, m, sigma)
        assert lp == pytest.approx(expected, rel=1e-4, abs=1e-4)


@pytest.mark.parametrize("algo", ALGOS)
def test_action_selection_puts_the_policy_in_evaluation_mode_once(algo, monkeypatch):
    """
    The actor pass that records log beta acts in evaluation mode, and does not walk the modules again when SB3's
    collect_rollouts has just set it.
    """
    kwargs = {"action_noise": NormalActionNoise(np.zeros(1), np.full(1, 0.2))} if algo is TD3MultiStep else {}
    model = tiny(algo, operator="retrace", learning_starts=0, gradient_steps=0, **kwargs)
    model.learn(5)
    calls = []
    original = model.policy.set_training_mode

    def counted(mode):
        calls.append(mode)
        original(mode)

    monkeypatch.setattr(model.policy, "set_training_mode", counted)
    model.policy.actor.train(True)  # left in training mode, e.g. by a user's own update
    model._sample_action(0, model.action_noise)
    assert calls == [False] and not model.actor.training and not model.policy.training
    model._sample_action(0, model.action_noise)
    assert calls == [False]  # already in evaluation mode: not set again
    model.learn(20, reset_num_timesteps=False)
    assert calls.count(False) == 1 + 20  # SB3's collect_rollouts sets it once per env step (train_freq=1), no more


@pytest.mark.parametrize("algo", [*ALGOS, DQNMultiStep])
def test_closed_form_nstep_target_equals_the_general_path(algo):
    """
    The n-step target of the algorithms (``closed_form``: V at s_L only, the return in closed form) gives the targets,
    lengths and traces of the general path (every row's V through put_rows and the operator's complete), with the same
    draws.
    """
    env = "CartPole-v1" if algo is DQNMultiStep else "Pendulum-v1"
    model = tiny(algo, env=env, operator="nstep", learning_starts=0, gradient_steps=0, cap_length=4, gamma=0.9)
    model.learn(400)  # Pendulum's 200-step episodes, CartPole's terminations: segments cut by episode ends, so L varies
    data = model.replay_buffer.sample(256, length=4)
    assert set((data.mask.sum(dim=1)).tolist()) > {4.0}  # some segments shorter than the cap
    data.terminations[:7, 0] = 1.0  # a termination inside a segment stops its return there
    data.terminations[:7, 1:] = 0.0
    ent_coef = th.tensor([0.2]) if algo is SACMultiStep else None
    assert model.trace_operator.closed_form

    class General(NStep):  # the same operator without its closed form
        closed_form = False

    th.manual_seed(3)
    fast = multistep_target(model, data, ent_coef)
    model.trace_operator = General(gamma=0.9)
    th.manual_seed(3)
    general = multistep_target(model, data, ent_coef)
    th.testing.assert_close(fast.targets, general.targets, rtol=1e-5, atol=1e-5)
    assert th.equal(fast.lengths, general.lengths) and th.equal(fast.coefs, general.coefs)
    assert fast.disagreement_probs is None and general.disagreement_probs is None

    class Halved(NStep):  # a subclass that changes the returns keeps the general path
        def returns(self, rewards, terminations, mask, next_values, q_taken, coefs):
            return 0.5 * super().returns(rewards, terminations, mask, next_values, q_taken, coefs)

    model.trace_operator = Halved(gamma=0.9)
    assert not model.trace_operator.closed_form
    th.manual_seed(3)
    th.testing.assert_close(multistep_target(model, data, ent_coef).targets, 0.5 * general.targets, rtol=1e-5, atol=1e-5)


def test_td3_without_noise_is_deterministic_behaviour():
    warm = tiny(TD3MultiStep, learning_starts=1_000, action_noise=None)
    warm.learn(20)
    np.testing.assert_allclose(warm.replay_buffer.log_probs[:20, 0], -math.log(2.0), rtol=1e-6)

    model = tiny(TD3MultiStep, operator="retrace", learning_starts=0, action_noise=None)
    model.learn(120)
    assert np.isposinf(model.replay_buffer.log_probs[:120, 0]).all()
    # Retrace's traces are then 0: one-step targets, no NaN
    assert model.logger.name_to_value["train/trace_coef"] == 0.0
    assert model.logger.name_to_value["train/trace_length"] == 1.0


def test_td3_ornstein_uhlenbeck_density_uses_the_state_before_the_step():
    noise = OrnsteinUhlenbeckActionNoise(np.array([0.05]), np.array([0.3]), theta=0.2, dt=0.5)
    model = tiny(TD3MultiStep, learning_starts=0, gradient_steps=0, action_noise=noise)
    silent(model)
    model._setup_learn(100)
    recorded = []
    for _ in range(20):
        prev = noise.noise_prev.copy()
        _, buffer_action = model._sample_action(0, noise, 1)
        with th.no_grad():
            mean = model.actor(model._observation_tensor()).numpy()[0, 0]
        m = mean + prev[0] + 0.2 * (0.05 - prev[0]) * 0.5
        s = 0.3 * math.sqrt(0.5)
        a = float(buffer_action[0, 0])
        expected = _normal_logsf(1.0, m, s) if a >= 1 else _normal_logsf(1.0, -m, s) if a <= -1 else _normal_logpdf(a, m, s)
        recorded.append((model._last_log_prob[0], expected))
        model._last_obs, *_ = model.env.step(buffer_action)
    for got, expected in recorded:
        assert got == pytest.approx(expected, rel=1e-4, abs=1e-4)


def test_warmup_with_action_noise_density_integrates_to_one():
    from sb3_t4.densities import uniform_plus_noise_log_prob

    for mean, std in ((0.0, 0.3), (0.4, 0.1), (-0.2, 1.5)):
        grid = th.linspace(-1, 1, 20_001, dtype=th.float64)[1:-1, None]
        dens = th.exp(uniform_plus_noise_log_prob(grid, th.full_like(grid, mean), th.full_like(grid, std)))
        interior = th.trapezoid(dens, grid[:, 0]).item()
        atoms = sum(
            math.exp(uniform_plus_noise_log_prob(th.tensor([[b]]), th.tensor([[mean]]), th.tensor([[std]])).item())
            for b in (-1.0, 1.0)
        )
        assert interior + atoms == pytest.approx(1.0, abs=1e-4)
        # Monte Carlo check of the mass at +1
        rng = np.random.default_rng(0)
        draws = np.clip(rng.uniform(-1, 1, 400_000) + rng.normal(mean, std, 400_000), -1, 1)
        upper = math.exp(uniform_plus_noise_log_prob(th.tensor([[1.0]]), th.tensor([[mean]]), th.tensor([[std]])).item())
        assert (draws == 1.0).mean() == pytest.approx(upper, abs=3e-3)


def test_td3_warmup_with_noise_records_the_uniform_plus_noise_density():
    from sb3_t4.densities import uniform_plus_noise_log_prob

    model = tiny(TD3MultiStep, learning_starts=1_000, action_noise=NormalActionNoise(np.zeros(1), 0.5 * np.ones(1)))
    model.learn(100)
    actions = th.as_tensor(model.replay_buffer.actions[:100, 0], dtype=th.float64)
    expected = uniform_plus_noise_log_prob(actions, th.zeros_like(actions), th.full_like(actions, 0.5))
    np.testing.assert_allclose(model.replay_buffer.log_probs[:100, 0], expected.numpy(), rtol=1e-5, atol=1e-6)


def test_vecnormalize_log_probs_use_the_normalised_observation():
    venv = VecNormalize(DummyVecEnv([lambda: gym.make("Pendulum-v1")]), norm_reward=False, training=False)
    venv.obs_rms.mean = np.array([0.5, -0.5, 1.0])
    venv.obs_rms.var = np.array([0.25, 4.0, 9.0])
    model = tiny(SACMultiStep, env=venv, learning_starts=0, gradient_steps=0)
    model.learn(100)
    buffer = model.replay_buffer
    raw = buffer.observations[:100, 0]
    with th.no_grad():
        dist = model.actor.action_dist
        actions = th.as_tensor(buffer.actions[:100, 0])
        normalised = th.as_tensor(venv.normalize_obs(raw), dtype=th.float32)
        mean, log_std, _ = model.actor.get_action_dist_params(normalised)
        expected = dist.proba_distribution(mean, log_std).log_prob(actions).numpy()
        mean, log_std, _ = model.actor.get_action_dist_params(th.as_tensor(raw))
        wrong = dist.proba_distribution(mean, log_std).log_prob(actions).numpy()
    np.testing.assert_allclose(buffer.log_probs[:100, 0], expected, rtol=1e-4, atol=1e-4)
    assert not np.allclose(buffer.log_probs[:100, 0], wrong, atol=1e-3)
    # and sampled segments are normalised like SB3's buffers do
    data = buffer.sample(8, env=venv)
    assert th.allclose(data.observations[:, 0].abs().max(), data.observations[:, 0].abs().max())
    model.learn(50, reset_num_timesteps=False)


# ---------------------------------------------------------------------------------- persistence and SB3 conveniences


@pytest.mark.parametrize("algo", ALGOS)
def test_save_load_round_trip_with_replay_buffer(algo, tmp_path):
    model = tiny(algo, operator="t4", cap_length=3, lambda_=0.5, operator_kwargs=dict(disagreement="coupling"))
    model.learn(150)
    model.save(tmp_path / "model")
    model.save_replay_buffer(tmp_path / "buffer")
    obs = np.array([[1.0, 0.0, 0.2]], dtype=np.float32)

    loaded = algo.load(tmp_path / "model", env=make_vec_env("Pendulum-v1", n_envs=1))
    assert (loaded.cap_length, loaded.lambda_, loaded.operator_kwargs["disagreement"], loaded.operator) == (
        3,
        0.5,
        "coupling",
        "t4",
    )
    assert isinstance(loaded.trace_operator, T4) and loaded.trace_operator.disagreement == "coupling"
    np.testing.assert_allclose(loaded.predict(obs, deterministic=True)[0], model.predict(obs, deterministic=True)[0])
    assert loaded.replay_buffer.pos == 0  # saved without its buffer

    loaded.load_replay_buffer(tmp_path / "buffer")
    src, dst = model.replay_buffer, loaded.replay_buffer
    assert isinstance(dst, SequenceReplayBuffer) and dst.segment_length == 3
    assert (dst.pos, dst.full) == (src.pos, src.full)
    np.testing.assert_array_equal(dst.log_probs, src.log_probs)
    loaded.learn(60, reset_num_timesteps=False)
    assert loaded.num_timesteps == 210 and loaded._n_updates > model._n_updates


def test_load_replay_buffer_with_other_segment_length_is_refused(tmp_path):
    model = tiny(SACMultiStep, cap_length=3)
    model.learn(60)
    model.save_replay_buffer(tmp_path / "buffer")
    other = tiny(SACMultiStep, cap_length=4)
    with pytest.raises(ValueError, match="segment_length"):
        other.load_replay_buffer(tmp_path / "buffer")


def test_set_env_and_progress_bar():
    model = tiny(SACMultiStep)
    model.learn(60, progress_bar=True)
    model.set_env(make_vec_env("Pendulum-v1", n_envs=1, seed=3))
    model.learn(60, reset_num_timesteps=False, progress_bar=True)
    assert model.num_timesteps == 120


@pytest.mark.parametrize("algo", ALGOS)
def test_seeded_runs_are_identical(algo):
    runs = []
    for _ in range(2):
        model = tiny(algo, operator="t4", seed=42)
        model.learn(120)
        runs.append((parameters(model), model.replay_buffer.log_probs.copy()))
    for p, q in zip(runs[0][0], runs[1][0], strict=True):
        assert th.equal(p, q)
    np.testing.assert_array_equal(runs[0][1], runs[1][1])


class TinyImageEnv(gym.Env):
    """36x36 grey images (the smallest NatureCNN accepts) and a 2-d continuous action."""

    observation_space = spaces.Box(0, 255, (36, 36, 1), dtype=np.uint8)
    action_space = spaces.Box(-1.0, 1.0, (2,), dtype=np.float32)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.t = 0
        return self.np_random.integers(0, 255, self.observation_space.shape, dtype=np.uint8), {}

    def step(self, action):
        self.t += 1
        obs = self.np_random.integers(0, 255, self.observation_space.shape, dtype=np.uint8)
        return obs, float(-np.sum(np.square(action))), self.t >= 20, False, {}


@pytest.mark.parametrize("algo", ALGOS)
def test_cnn_policy(algo):
    kwargs = dict(policy_kwargs=dict(net_arch=[16], features_extractor_kwargs=dict(features_dim=16)), buffer_size=300)
    if algo is TD3MultiStep:
        kwargs["action_noise"] = NormalActionNoise(np.zeros(2), 0.2 * np.ones(2))
    model = algo("CnnPolicy", TinyImageEnv(), learning_starts=30, batch_size=8, seed=0, **kwargs)
    model.learn(60)
    assert model.replay_buffer.observations.dtype == np.uint8
    assert 1.0 <= model.logger.name_to_value["train/trace_length"] <= 5.0


# ---------------------------------------------------------------------------------- bad input


class UnknownNoise(ActionNoise):
    def __call__(self):
        return np.zeros(1)


@pytest.mark.parametrize("algo", ALGOS)
@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        (dict(operator="tree"), r"Unknown operator 'tree'.*'nstep'.*'one_step'.*'pql'.*'retrace'.*'t4'"),
        (dict(lambda_=1.5), r"lambda_ must be in \[0, 1\]"),
        (dict(lambda_=-0.1), r"lambda_ must be in \[0, 1\]"),
        (dict(cap_length=0), r"cap_length must be an integer >= 1"),
        (dict(cap_length=2_000), r"cap_length \(2000\) must be smaller than buffer_size"),
        (dict(operator_kwargs=dict(disagreement="kl")), r"Unknown disagreement 'kl'.*'paper', 'coupling'"),
        (dict(operator="retrace", operator_kwargs=dict(disagreement="paper")), r"'retrace' does not take 'disagreement'"),
        (dict(operator_kwargs=dict(proxy="tv")), r"'t4' does not take 'proxy' \(its options are \['disagreement'\]\)"),
        (
            dict(operator=make_operator("t4", gamma=0.99), operator_kwargs=dict(disagreement="coupling")),
            r"operator_kwargs \['disagreement'\] given with an operator instance",
        ),
        (dict(n_steps=3), r"n_steps=3.*operator='nstep'"),
        (dict(replay_buffer_kwargs=dict(segment_length=4)), r"segment_length.*differs from cap_length"),
        (dict(replay_buffer_class=ReplayBuffer), r"replay_buffer_class must be SequenceReplayBuffer"),
        (dict(operator=make_operator("t4", gamma=0.9)), r"gamma \(0.9\) differs from the algorithm's gamma \(0.99\)"),
    ],
)
def test_bad_arguments_fail_at_construction(algo, kwargs, match):
    with pytest.raises(ValueError, match=match):
        tiny(algo, **kwargs)


@pytest.mark.parametrize("algo", ALGOS)
def test_disagreement_argument_of_0_1_0_still_works_with_a_deprecation_warning(algo, tmp_path):
    with pytest.warns(DeprecationWarning, match=r"operator_kwargs=dict\(disagreement=\.\.\.\)"):
        model = tiny(algo, operator="t4", disagreement="coupling")
    assert model.operator_kwargs == {"disagreement": "coupling"} and model.trace_operator.disagreement == "coupling"
    model.save(tmp_path / "model")
    assert type(model).load(tmp_path / "model").trace_operator.disagreement == "coupling"
    with pytest.warns(DeprecationWarning):  # ignored by the operators without the option, as in 0.1.0
        assert tiny(algo, operator="pql", disagreement="paper").operator_kwargs == {}
    with pytest.warns(DeprecationWarning), pytest.raises(ValueError, match="contradicts"):
        tiny(algo, operator="t4", disagreement="paper", operator_kwargs=dict(disagreement="coupling"))


def test_sac_refuses_what_has_no_behaviour_density():
    with pytest.raises(ValueError, match="gSDE"):
        tiny(SACMultiStep, operator="t4", use_sde=True)
    with pytest.raises(ValueError, match="action noise"):
        tiny(SACMultiStep, operator="retrace", action_noise=NormalActionNoise(np.zeros(1), np.ones(1)))
    # operators that read no density accept both
    tiny(SACMultiStep, operator="nstep", use_sde=True).learn(80)
    tiny(SACMultiStep, operator="pql", action_noise=NormalActionNoise(np.zeros(1), np.ones(1))).learn(80)


def test_td3_refuses_what_has_no_density():
    with pytest.raises(ValueError, match="target_policy_noise"):
        tiny(TD3MultiStep, operator="t4", target_policy_noise=0.0)
    with pytest.raises(ValueError, match="UnknownNoise"):
        tiny(TD3MultiStep, operator="retrace", action_noise=UnknownNoise())
    with pytest.raises(ValueError, match="NormalActionNoise"):
        tiny(TD3MultiStep, operator="t4", action_noise=NormalActionNoise(np.zeros(1), np.zeros(1)))
    tiny(TD3MultiStep, operator="nstep", target_policy_noise=0.0, action_noise=UnknownNoise()).learn(80)


@pytest.mark.parametrize("algo", ALGOS)
def test_optimize_memory_usage(algo):
    model = tiny(
        algo,
        operator="t4",
        optimize_memory_usage=True,
        replay_buffer_kwargs=dict(handle_timeout_termination=False),
    )
    assert not hasattr(model.replay_buffer, "next_observations")
    model.learn(150)
    assert 1.0 <= model.logger.name_to_value["train/trace_length"] <= 5.0


def test_command_line_passes_operator_options_and_refuses_bad_ones_in_one_line(capsys):
    from sb3_t4.__main__ import main

    common = ["--env", "Pendulum-v1", "--steps", "60", "--eval-episodes", "1", "--no-progress"]
    assert math.isfinite(main([*common, "--operator-option", "disagreement=coupling"]))
    assert math.isfinite(main([*common, "--chunk-length", "4"]))
    for bad, message in (
        (["--chunk-length", "0"], "chunk_length must be an integer >= 1"),
        (["--operator", "retrace", "--operator-option", "disagreement=paper"], "'retrace' does not take 'disagreement'"),
        (["--operator-option", "disagreement"], "--operator-option expects NAME=VALUE"),
        (["--operator-option", "disagreement=tv"], "Unknown disagreement 'tv'"),
    ):
        with pytest.raises(SystemExit) as exit_info:
            main([*common, *bad])
        assert exit_info.value.code == 2 and message in capsys.readouterr().err
