"""Tests of the tabular theory lab (``sb3_t4.tabular``)."""

from __future__ import annotations

import math
import subprocess
import sys

import numpy as np
import pandas as pd
import pytest
import torch as th

from sb3_t4.operators import disagreement_probability, make_operator
from sb3_t4.tabular import (
    CoupledChains,
    FiniteMDP,
    action_tv,
    check_gamma,
    disagreement_probabilities,
    expected_disagreement,
    expected_operator,
    expected_truncation_length,
    from_toy_text,
    greedy_policy,
    lemma2_constants,
    lemma2_rhs,
    make_policy,
    mixing_time,
    operator_inputs,
    overlap_matrix,
    q_pi,
    random_mdp,
    sample_segments,
    sampled_targets,
    state_kernel,
    state_tv,
    theorem1_bound,
    tv_to_stationary,
    uniform_policy,
    value_iteration,
)

OPERATOR_CASES = [
    ("one_step", {}),
    ("nstep", {}),
    ("pql", {}),
    ("retrace", {}),
    ("t4", {"disagreement": "paper"}),
    ("t4", {"disagreement": "coupling"}),
]


@pytest.fixture(scope="module")
def tiny() -> tuple[FiniteMDP, np.ndarray, np.ndarray]:
    """3 states, 2 actions, a terminal outcome; stochastic behaviour, a target deterministic in state 0."""
    mdp = random_mdp(3, 2, seed=1, termination_prob=0.2)
    rng = np.random.default_rng(0)
    behaviour = rng.dirichlet(np.ones(2), size=3)
    target = rng.dirichlet(np.ones(2), size=3)
    target[0] = [1.0, 0.0]
    return mdp, behaviour, target


def two_state_mdp() -> FiniteMDP:
    """Action 0 stays, action 1 switches; reward 1 for staying."""
    transitions = np.zeros((2, 2, 2))
    transitions[0, 0, 0] = transitions[1, 0, 1] = 1.0
    transitions[0, 1, 1] = transitions[1, 1, 0] = 1.0
    rewards = np.zeros((2, 2, 2))
    rewards[:, 0, :] = 1.0
    return FiniteMDP(transitions, rewards, np.array([1.0, 0.0]), name="two-state")


TWO_STATE_BEHAVIOUR = np.array([[0.8, 0.2], [0.3, 0.7]])
TWO_STATE_TARGET = np.array([[1.0, 0.0], [1.0, 0.0]])


# --------------------------------------------------------------------------------------
# Exact expected operators
# --------------------------------------------------------------------------------------


def _monte_carlo(mdp, behaviour, target, name, kwargs, gamma, lambda_, cap, q, n, seed):
    rng = np.random.default_rng(seed)
    states = np.repeat(np.arange(mdp.n_states), mdp.n_actions * n)
    actions = np.tile(np.repeat(np.arange(mdp.n_actions), n), mdp.n_states)
    segments = sample_segments(mdp, behaviour, states, actions, cap, rng)
    inputs = operator_inputs(segments, q, behaviour, target)
    operator = make_operator(name, gamma, lambda_, **kwargs)
    targets, lengths = sampled_targets(operator, inputs, th.Generator().manual_seed(seed))
    targets = targets.reshape(mdp.n_states, mdp.n_actions, n)
    return targets.mean(axis=-1), targets.std(axis=-1, ddof=1) / math.sqrt(n), lengths


@pytest.mark.parametrize("name,kwargs", OPERATOR_CASES)
@pytest.mark.parametrize("gamma,cap", [(0.8, 4), (0.5, 4)])
def test_expected_operator_matches_monte_carlo(tiny, name, kwargs, gamma, cap):
    mdp, behaviour, target = tiny
    q = np.random.default_rng(3).normal(size=(mdp.n_states, mdp.n_actions))
    mean, se, _ = _monte_carlo(mdp, behaviour, target, name, kwargs, gamma, 0.7, cap, q, 20_000, seed=11)
    exact = expected_operator(mdp, name, gamma, behaviour, target, 0.7, cap, kwargs.get("disagreement", "paper"))(q)
    assert np.all(np.isfinite(mean))
    np.testing.assert_array_less(np.abs(mean - exact), 5 * se + 1e-9)


def test_t4_horizon_caps_the_sum(tiny):
    mdp, behaviour, target = tiny
    # gamma = 0.5: H = 2, so any cap >= 2 gives the same operator
    capped = expected_operator(mdp, "t4", 0.5, behaviour, target, 0.7, 2)
    longer = expected_operator(mdp, "t4", 0.5, behaviour, target, 0.7, 7)
    assert longer.length == 2
    np.testing.assert_allclose(capped.matrix, longer.matrix, atol=1e-14)
    untruncated = expected_operator(mdp, "t4", 0.5, behaviour, target, 0.7, math.inf, use_horizon=False)
    assert not np.allclose(untruncated.matrix, capped.matrix)


def test_nstep_and_one_step_closed_forms(tiny):
    mdp, behaviour, target = tiny
    one = expected_operator(mdp, "one_step", 0.8, behaviour, target)
    for name in ("nstep", "pql", "retrace", "t4"):
        op = expected_operator(mdp, name, 0.8, behaviour, target, 0.7, 1)
        np.testing.assert_allclose(op.matrix, one.matrix, atol=1e-14)
        np.testing.assert_allclose(op.offset, one.offset, atol=1e-14)
    # pql at lambda = 1 is the uncorrected n-step return
    pql = expected_operator(mdp, "pql", 0.8, behaviour, target, 1.0, 4)
    nstep = expected_operator(mdp, "nstep", 0.8, behaviour, target, 1.0, 4)
    np.testing.assert_allclose(pql.matrix, nstep.matrix, atol=1e-12)
    np.testing.assert_allclose(pql.offset, nstep.offset, atol=1e-12)


@pytest.mark.parametrize("cap", [1, 3, math.inf])
def test_qpi_is_the_fixed_point_where_the_paper_says_so(tiny, cap):
    mdp, behaviour, target = tiny
    gamma = 0.8
    q_target = q_pi(mdp, target, gamma)
    cases = [("one_step", "paper", True), ("retrace", "paper", True), ("t4", "paper", True), ("t4", "coupling", True)]
    cases += [("t4", "paper", False), ("t4", "coupling", False)]
    for name, kind, horizon in cases:
        op = expected_operator(mdp, name, gamma, behaviour, target, 0.7, cap, kind, use_horizon=horizon)
        np.testing.assert_allclose(op(q_target), q_target, atol=1e-10)
        np.testing.assert_allclose(op.fixed_point(), q_target, atol=1e-9)
    if cap != 1:
        # Uncorrected n-step and Peng's Q(lambda) are biased off-policy...
        for name in ("nstep", "pql"):
            op = expected_operator(mdp, name, gamma, behaviour, target, 0.7, cap)
            assert np.abs(op.fixed_point() - q_target).max() > 1e-3
    # ... and unbiased on-policy.
    on_policy = q_pi(mdp, behaviour, gamma)
    for name in ("nstep", "pql", "retrace", "t4"):
        op = expected_operator(mdp, name, gamma, behaviour, behaviour, 0.7, cap)
        np.testing.assert_allclose(op.fixed_point(), on_policy, atol=1e-9)


def test_contraction_quantities(tiny):
    mdp, behaviour, target = tiny
    one = expected_operator(mdp, "one_step", 0.8, behaviour, target)
    assert one.sup_modulus <= 0.8 + 1e-12
    retrace = expected_operator(mdp, "retrace", 0.8, behaviour, target, 1.0, math.inf)
    assert retrace.sup_modulus <= 0.8 + 1e-12  # conservative traces: modulus <= gamma
    assert retrace.spectral_radius <= retrace.sup_modulus + 1e-12


def test_theorem1_bound_values():
    bound = theorem1_bound(0.3, 1.0, 1.0)
    assert bound["conditions_hold"]
    assert bound["eta"] == pytest.approx((0.3 + 2 * 0.09) / 0.7)
    assert bound["lambda_max"] == pytest.approx(1.0)
    assert not theorem1_bound(0.5, 0.5, 1.0)["gamma_ok"]  # gamma < 1 / (1 + xi) is strict
    assert theorem1_bound(0.99, 1.0, 0.0)["conditions_hold"]
    assert theorem1_bound(0.99, 1.0, 0.0)["eta"] == pytest.approx(0.99)
    tight = theorem1_bound(0.4, 1.0, 1.0)
    assert tight["lambda_max"] == pytest.approx((1 - 0.8) / (2 * 0.16))
    assert not tight["lambda_ok"]


# --------------------------------------------------------------------------------------
# Diagnostics
# --------------------------------------------------------------------------------------


def test_tv_and_overlap_on_two_state_mdp():
    mdp = two_state_mdp()
    # P^beta(0) = (0.8, 0.2), P^beta(1) = (0.7, 0.3); P^pi(0) = (1, 0), P^pi(1) = (0, 1)
    np.testing.assert_allclose(state_kernel(mdp, TWO_STATE_BEHAVIOUR), [[0.8, 0.2], [0.7, 0.3]])
    np.testing.assert_allclose(state_tv(mdp, TWO_STATE_BEHAVIOUR, TWO_STATE_TARGET), [0.2, 0.7])
    np.testing.assert_allclose(overlap_matrix(mdp, TWO_STATE_BEHAVIOUR, TWO_STATE_TARGET), [[0.8, 0.2], [0.7, 0.3]])
    np.testing.assert_allclose(action_tv(TWO_STATE_BEHAVIOUR, TWO_STATE_TARGET), [0.2, 0.7])
    # paper proxy mean 1 - sum_a beta min(beta, pi); coupling mean = action TV
    np.testing.assert_allclose(expected_disagreement(TWO_STATE_BEHAVIOUR, TWO_STATE_TARGET, "paper"), [1 - 0.64, 1 - 0.09])
    np.testing.assert_allclose(expected_disagreement(TWO_STATE_BEHAVIOUR, TWO_STATE_TARGET, "coupling"), [0.2, 0.7])
    constants = lemma2_constants(
        state_tv(mdp, TWO_STATE_BEHAVIOUR, TWO_STATE_TARGET), overlap_matrix(mdp, TWO_STATE_BEHAVIOUR, TWO_STATE_TARGET)
    )
    assert constants["d"] == pytest.approx(0.7)
    assert constants["rho"] == pytest.approx(0.2)
    assert constants["assumption_holds"]  # 0 < rho = 0.2 < 1 - d = 0.3


def test_state_tv_is_below_action_tv_when_actions_collide():
    # Both actions of state 0 lead to state 1: the policies differ but the kernels agree.
    transitions = np.zeros((2, 2, 2))
    transitions[0, :, 1] = 1.0
    transitions[1, 0, 0] = transitions[1, 1, 1] = 1.0
    mdp = FiniteMDP(transitions, np.zeros_like(transitions), np.array([1.0, 0.0]))
    beta = np.array([[0.5, 0.5], [0.5, 0.5]])
    pi = np.array([[1.0, 0.0], [1.0, 0.0]])
    np.testing.assert_allclose(state_tv(mdp, beta, pi), [0.0, 0.5])
    np.testing.assert_allclose(action_tv(beta, pi), [0.5, 0.5])


def test_restart_kernel_is_stochastic(tiny):
    mdp, behaviour, _ = tiny
    kernel = state_kernel(mdp, behaviour)
    np.testing.assert_allclose(kernel.sum(axis=1), 1.0)


def test_proxies_match_the_deep_operators():
    rng = np.random.default_rng(5)
    beta = rng.dirichlet(np.ones(4), size=6)
    pi = rng.dirichlet(np.ones(4), size=6)
    pi[0] = [0.0, 1.0, 0.0, 0.0]
    with np.errstate(divide="ignore"):
        log_mu = th.as_tensor(np.log(beta).reshape(-1, 1)).repeat(1, 2)
        log_pi = th.as_tensor(np.log(pi).reshape(-1, 1)).repeat(1, 2)
    mask = th.ones_like(log_mu)
    for kind in ("paper", "coupling"):
        deep = disagreement_probability(log_pi, log_mu, mask, kind)[:, 1].numpy().reshape(6, 4)
        np.testing.assert_allclose(disagreement_probabilities(beta, pi, kind), deep, atol=1e-12)


def test_meeting_times_two_state_exact_and_simulated():
    mdp = two_state_mdp()
    chains = CoupledChains.from_mdp(mdp, TWO_STATE_BEHAVIOUR, TWO_STATE_TARGET)
    # From (0, 0): meet w.p. 0.8, else (1, 0), which meets w.p. 0.7 each step; from (1, 1): meet w.p. 0.3, else (0, 1),
    # which meets w.p. 0.2 each step.
    exact = chains.expected_meeting_times()
    np.testing.assert_allclose(exact, [1 + 0.2 / 0.7, 1 + 0.7 / 0.2])
    rng = np.random.default_rng(0)
    for state in (0, 1):
        simulated = chains.simulate_meeting_times(np.full(20_000, state), rng)
        se = simulated.std(ddof=1) / math.sqrt(simulated.size)
        assert abs(simulated.mean() - exact[state]) < 5 * se
    survival = chains.survival(np.array([1.0, 0.0]), 50)
    assert survival[0] == 1.0 and survival[1] == pytest.approx(0.2)
    assert survival.sum() == pytest.approx(exact[0], rel=1e-6)


def test_lemma2_rhs_is_the_two_state_chain_average():
    d, rho, first = 0.3, 0.2, 0.9
    chain = np.array([[1 - d, d], [rho, 1 - rho]])
    dist = np.array([1 - first, first])
    averages = []
    total = 0.0
    for t in range(1, 30):
        total += dist[1]
        averages.append(total / t)
        dist = dist @ chain
    np.testing.assert_allclose(lemma2_rhs(np.arange(1, 30), d, rho, first), averages, atol=1e-12)


def test_lemma2_bound_holds_on_a_dense_random_mdp():
    mdp = random_mdp(6, 3, seed=2)
    q_star, _ = value_iteration(mdp, 0.9)
    beta, pi = uniform_policy(mdp), greedy_policy(q_star)
    constants = lemma2_constants(state_tv(mdp, beta, pi), overlap_matrix(mdp, beta, pi))
    assert constants["assumption_holds"]
    curve = CoupledChains.from_mdp(mdp, beta, pi).disagreement_curve(mdp.initial, 60)
    t = np.arange(1, 61)
    rhs = lemma2_rhs(t, constants["d"], constants["rho"], curve[0])
    assert np.all(np.cumsum(curve) / t <= rhs + 1e-12)


def test_mixing_time_of_a_two_state_chain():
    a, b = 0.3, 0.1
    kernel = np.array([[1 - a, a], [b, 1 - b]])
    mu = np.array([b, a]) / (a + b)
    curve = tv_to_stationary(kernel, 40)
    np.testing.assert_allclose(curve, mu.max() * abs(1 - a - b) ** np.arange(41), atol=1e-12)
    for eps in (1 / (2 * math.e), 0.25, 0.01):
        assert mixing_time(kernel, eps) == float(np.argmax(curve <= eps))
    assert math.isinf(mixing_time(np.array([[0.0, 1.0], [1.0, 0.0]]), 0.25, t_max=200))  # periodic


def test_expected_truncation_length_matches_t4_lengths(tiny):
    mdp, behaviour, target = tiny
    gamma, cap, n = 0.8, 6, 40_000  # H = 5 < cap
    rng = np.random.default_rng(4)
    states = rng.choice(mdp.n_states, size=n, p=mdp.initial)
    actions = (rng.random(n)[:, None] > np.cumsum(behaviour[states], axis=1)).sum(axis=1)
    segments = sample_segments(mdp, behaviour, states, actions, cap, rng)
    inputs = operator_inputs(segments, np.zeros((mdp.n_states, mdp.n_actions)), behaviour, target)
    for kind in ("paper", "coupling"):
        _, lengths = sampled_targets(make_operator("t4", gamma, 0.7, disagreement=kind), inputs, th.Generator().manual_seed(1))
        exact = expected_truncation_length(mdp, behaviour, disagreement_probabilities(behaviour, target, kind), 5.0, cap)
        assert abs(lengths.mean() - exact) < 5 * lengths.std() / math.sqrt(n)


# --------------------------------------------------------------------------------------
# MDPs and inputs
# --------------------------------------------------------------------------------------


def test_cliffwalking_table():
    mdp = from_toy_text("CliffWalking-v1")
    assert (mdp.n_states, mdp.n_actions, mdp.transitions.shape[-1]) == (47, 4, 48)
    assert mdp.grid_shape == (4, 12)
    start = int(np.flatnonzero(mdp.env_states == 36)[0])
    assert mdp.initial[start] == 1.0
    q_star, _ = value_iteration(mdp, 0.9)
    # 13 steps of reward -1 along the cliff edge
    assert q_star[start].max() == pytest.approx(-(1 - 0.9**13) / 0.1, abs=1e-8)
    np.testing.assert_allclose(q_pi(mdp, greedy_policy(q_star), 0.9), q_star, atol=1e-8)


def test_frozenlake_table():
    mdp = from_toy_text("FrozenLake-v1")
    assert (mdp.n_states, mdp.n_actions, mdp.transitions.shape[-1]) == (11, 4, 16)
    np.testing.assert_allclose(mdp.transitions.sum(axis=-1), 1.0)


def test_policies():
    q = np.array([[1.0, 2.0, 2.0], [0.0, -1.0, 3.0]])
    mdp = random_mdp(2, 3, seed=0)
    np.testing.assert_allclose(make_policy("optimal", mdp, q), [[0, 1, 0], [0, 0, 1]])
    np.testing.assert_allclose(make_policy("eps:0.3", mdp, q)[0], [0.1, 0.8, 0.1])
    softmax = make_policy("softmax:1", mdp, q)
    np.testing.assert_allclose(softmax.sum(axis=1), 1.0)
    np.testing.assert_allclose(make_policy("uniform", mdp, q), 1 / 3)
    with pytest.raises(ValueError, match="unknown policy"):
        make_policy("greedyish", mdp, q)


# --------------------------------------------------------------------------------------
# Bad input
# --------------------------------------------------------------------------------------


def _valid_tables():
    transitions = np.full((2, 2, 3), 1 / 3)
    return transitions, np.zeros_like(transitions), np.array([0.5, 0.5])


def test_non_finite_tables_are_refused():
    transitions, rewards, initial = _valid_tables()
    bad = transitions.copy()
    bad[0, 1, 2] = np.nan
    with pytest.raises(ValueError, match="non-finite"):
        FiniteMDP(bad, rewards, initial)
    bad_rewards = rewards.copy()
    bad_rewards[1, 0, 0] = np.inf
    with pytest.raises(ValueError, match="rewards has a non-finite"):
        FiniteMDP(transitions, bad_rewards, initial)


def test_probabilities_must_sum_to_one():
    transitions, rewards, initial = _valid_tables()
    bad = transitions.copy()
    bad[1, 1, 0] += 0.1
    with pytest.raises(ValueError, match=r"does not sum to 1 at index \(1, 1\)"):
        FiniteMDP(bad, rewards, initial)
    with pytest.raises(ValueError, match="initial does not sum to 1"):
        FiniteMDP(transitions, rewards, np.array([0.5, 0.6]))
    negative = transitions.copy()
    negative[0, 0] = [1.5, -0.5, 0.0]
    with pytest.raises(ValueError, match="negative probability"):
        FiniteMDP(negative, rewards, initial)
    with pytest.raises(ValueError, match="shape"):
        FiniteMDP(transitions[:, :, :1], rewards[:, :, :1], initial)
    mdp = FiniteMDP(transitions, rewards, initial)
    with pytest.raises(ValueError, match="policy does not sum to 1"):
        q_pi(mdp, np.array([[0.5, 0.4], [0.5, 0.5]]), 0.9)
    with pytest.raises(ValueError, match="behaviour must have shape"):
        expected_operator(mdp, "t4", 0.9, np.ones((3, 2)) / 2, np.ones((2, 2)) / 2)


@pytest.mark.parametrize("gamma", [1.0, -0.1, 1.5, math.nan, math.inf, "x"])
def test_gamma_outside_unit_interval_is_refused(gamma):
    transitions, rewards, initial = _valid_tables()
    mdp = FiniteMDP(transitions, rewards, initial)
    with pytest.raises(ValueError, match="gamma"):
        check_gamma(gamma)
    with pytest.raises(ValueError, match="gamma"):
        q_pi(mdp, uniform_policy(mdp), gamma)
    with pytest.raises(ValueError, match="gamma"):
        value_iteration(mdp, gamma)
    with pytest.raises(ValueError, match="gamma"):
        expected_operator(mdp, "retrace", gamma, uniform_policy(mdp), uniform_policy(mdp))


def test_other_bad_arguments():
    transitions, rewards, initial = _valid_tables()
    mdp = FiniteMDP(transitions, rewards, initial)
    beta = uniform_policy(mdp)
    with pytest.raises(ValueError, match="Unknown operator"):
        expected_operator(mdp, "tree_backup", 0.9, beta, beta)
    with pytest.raises(ValueError, match="cap_length"):
        expected_operator(mdp, "nstep", 0.9, beta, beta, cap_length=0)
    with pytest.raises(ValueError, match="lambda_"):
        expected_operator(mdp, "pql", 0.9, beta, beta, lambda_=1.5)
    with pytest.raises(ValueError, match="disagreement"):
        disagreement_probabilities(beta, beta, "tv")
    with pytest.raises(ValueError, match="no transition table"):
        from_toy_text("CartPole-v1")


# --------------------------------------------------------------------------------------
# Command line
# --------------------------------------------------------------------------------------


def test_command_line_writes_the_report(tmp_path):
    command = [
        sys.executable, "-m", "sb3_t4.tabular", "--env", "random", "--n-states", "4", "--n-actions", "2",
        "--out", str(tmp_path), "--iterations", "3", "--seeds", "2", "--meeting-samples", "100",
        "--grid-gammas", "0.5", "--grid-lambdas", "0.7", "--grid-caps", "1", "2", "inf", "--caps", "1", "2",
    ]  # fmt: skip
    subprocess.run(command, check=True, capture_output=True, timeout=300)
    summary = (tmp_path / "summary.md").read_text()
    assert "python -m sb3_t4.tabular --env random" in summary
    for name in ("random_operators.csv", "random_evaluation.csv", "random_meeting.csv", "lemma2.csv", "fig3b_lemma2.png"):
        assert (tmp_path / name).exists()


def test_each_section_computes_without_writing_and_its_writer_writes_those_numbers(tmp_path, monkeypatch):
    """
    The lab's sections compute in ``experiments`` and write nothing there (the run's folder and the working directory
    stay empty); ``report``'s writers put those numbers in the CSVs, at the CSVs' 6 significant digits.
    """
    from sb3_t4.tabular import experiments, report

    monkeypatch.chdir(tmp_path)
    config = experiments.LabConfig(
        envs=["random"], n_states=4, n_actions=2, meeting_samples=100, grid_gammas=[0.5], grid_lambdas=[0.7],
        grid_caps=[1, 2, math.inf], pairs=[("uniform", "optimal"), ("eps:0.5", "optimal")], out=tmp_path / "out",
    )  # fmt: skip
    setup = experiments.build_env("random", config)
    diagnostics = experiments.diagnostics_results(setup)
    frame, measured = experiments.lemma2_results([setup], {setup.tag: diagnostics}, t_max=20)
    rows, main = experiments.meeting_results(setup, config, np.random.default_rng(0))
    operators = experiments.operators_frame(setup, config)
    assert list(tmp_path.iterdir()) == []
    assert main["pair"] == "uniform -> optimal" and len(rows) == 2 and frame["t"].max() == 20

    out = tmp_path / "out"
    out.mkdir()
    report.write_diagnostics(setup, config, diagnostics, out)
    report.write_lemma2([setup], frame, measured, out)
    report.write_meeting(setup, rows, main, out)
    report.write_operators(setup, config, operators, out)
    written = {path.name for path in out.iterdir()}
    assert written == {
        *(f"random_{name}" for name in ("state_tv.csv", "overlap.csv", "fig3a.png", "meeting.csv", "meeting.png")),
        *("random_operators.csv", "random_contraction.png", "lemma2.csv", "fig3b_lemma2.png"),
    }
    close = dict(rtol=1e-5, atol=1e-12)
    state_tv = pd.read_csv(out / "random_state_tv.csv")
    np.testing.assert_allclose(state_tv["d_eq7"], diagnostics["d"], **close)
    np.testing.assert_allclose(state_tv["coupling_proxy_mean"], diagnostics["coupling"], **close)
    np.testing.assert_allclose(pd.read_csv(out / "random_overlap.csv", index_col=0).to_numpy(), diagnostics["rho"], **close)
    lemma2 = pd.read_csv(out / "lemma2.csv")
    assert len(lemma2) == len(frame)
    np.testing.assert_allclose(lemma2["rhs"], frame["rhs"], **close)
    meeting = pd.read_csv(out / "random_meeting.csv")
    np.testing.assert_allclose(meeting["ET_initial_exact"], [row["ET_initial_exact"] for row in rows], **close)
    written_operators = pd.read_csv(out / "random_operators.csv")
    assert list(written_operators.columns) == list(operators.columns)
    np.testing.assert_allclose(written_operators["sup_modulus"], operators["sup_modulus"], **close)


def test_command_line_refuses_bad_gamma(tmp_path):
    result = subprocess.run(
        [sys.executable, "-m", "sb3_t4.tabular", "--env", "random", "--gamma", "1.0", "--out", str(tmp_path)],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert result.returncode != 0
    assert "--gamma must be in [0, 1)" in result.stderr


# --------------------------------------------------------------------------------------
# Slow
# --------------------------------------------------------------------------------------


@pytest.mark.slow
@pytest.mark.parametrize("kind", ["paper", "coupling"])
def test_expected_t4_matches_monte_carlo_on_cliffwalking(kind):
    mdp = from_toy_text("CliffWalking-v1")
    q_star, _ = value_iteration(mdp, 0.9)
    beta, pi = make_policy("eps:0.5", mdp, q_star), make_policy("optimal", mdp, q_star)
    q = np.random.default_rng(0).normal(size=q_star.shape) * 10
    mean, se, _ = _monte_carlo(mdp, beta, pi, "t4", {"disagreement": kind}, 0.9, 0.7, 12, q, 3000, seed=2)
    exact = expected_operator(mdp, "t4", 0.9, beta, pi, 0.7, 12, kind)(q)
    np.testing.assert_array_less(np.abs(mean - exact), 5 * se + 1e-9)
