"""
The experiments of the tabular lab. Each section computes its numbers here and writes nothing: its CSV, its figure
and its part of the Markdown summary are written by :mod:`sb3_t4.tabular.report` (``write_<section>``).

Sections:

1. ``diagnostics``: ``d(s)``, ``rho(s, s')`` and the disagreement proxies (Figure 3a, Eq. 7, 16, 50).
2. ``lemma2``: Lemma 2's right-hand side against the exact time-averaged disagreement (Figure 3b).
3. ``meeting``: meeting times of maximally coupled chains, ``tau_mix`` and Eq. (42)-(43).
4. ``operators``: exact expected operators, fixed points, sup-norm moduli and Theorem 1.
5. ``evaluation``: sampled policy evaluation with ``sb3_t4.operators`` (bias and variance vs cap length).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import torch as th

from sb3_t4.operators import DISAGREEMENTS, TraceOperator, discount_horizon, make_operator
from sb3_t4.tabular.diagnostics import (
    CoupledChains,
    action_tv,
    disagreement_probabilities,
    expected_disagreement,
    expected_truncation_length,
    lemma2_constants,
    lemma2_rhs,
    mixing_time,
    overlap_matrix,
    state_kernel,
    state_tv,
    tv_to_stationary,
)
from sb3_t4.tabular.mdp import FiniteMDP, from_toy_text, make_policy, q_pi, random_mdp, value_iteration
from sb3_t4.tabular.operators import expected_operator, max_disagreement, theorem1_bound
from sb3_t4.tabular.sampling import operator_inputs, sample_segments, sampled_targets

__all__ = [
    "EVALUATION_OPERATORS",
    "EnvSetup",
    "LabConfig",
    "build_env",
    "diagnostics_results",
    "evaluation_checkpoints",
    "evaluation_frame",
    "lemma2_results",
    "meeting_results",
    "operators_frame",
]

#: Epsilon behind Eq. (42): ``||P^t - mu|| <~ E[T] / t <= 1 / (2e)`` gives ``t = 2e E[T]``.
EPS_EQ42 = 1.0 / (2.0 * math.e)
#: The customary threshold of the mixing time.
EPS_QUARTER = 0.25


@dataclass
class LabConfig:
    """
    Settings of one run of the lab (the command-line arguments).

    :param envs: environment specifications: gymnasium toy-text ids or ``"random"``
    :param out: output folder
    :param seed: master seed
    :param gamma: discount of the diagnostics, Eq. (43) and the evaluation experiment
    :param lambda_: trace decay of ``pql``, ``retrace`` and ``t4``
    :param behaviour: behaviour policy specification (``make_policy``)
    :param target: target policy specification
    :param caps: cap lengths of the evaluation experiment
    :param grid_gammas: discounts of the Theorem 1 grid
    :param grid_lambdas: trace decays of the Theorem 1 grid
    :param grid_caps: cap lengths of the Theorem 1 grid (``inf`` allowed)
    :param pairs: ``(behaviour, target)`` specifications for the meeting-time and operator grids
    :param seeds: independent runs of the evaluation experiment
    :param iterations: sampled policy-evaluation sweeps
    :param segments: segments per state-action pair and sweep
    :param step_size: ``Q <- Q + step_size (mean target - Q)``
    :param meeting_samples: simulated coupled chains per pair
    :param n_states: states of the random MDP
    :param n_actions: actions of the random MDP
    :param branching: next-state support of the random MDP (``None``: dense)
    """

    envs: list[str] = field(default_factory=lambda: ["CliffWalking-v1", "FrozenLake-v1", "random"])
    out: Path = Path("reports/tabular")
    seed: int = 0
    gamma: float = 0.9
    lambda_: float = 0.7
    behaviour: str = "uniform"
    target: str = "optimal"
    caps: list[int] = field(default_factory=lambda: [1, 2, 3, 5, 10, 20])
    grid_gammas: list[float] = field(default_factory=lambda: [0.3, 0.45, 0.6, 0.9, 0.99])
    grid_lambdas: list[float] = field(default_factory=lambda: [0.3, 0.7, 1.0])
    grid_caps: list[float] = field(default_factory=lambda: [1, 2, 3, 5, 10, 20, math.inf])
    pairs: list[tuple[str, str]] = field(
        default_factory=lambda: [
            ("uniform", "optimal"),
            ("eps:0.5", "optimal"),
            ("eps:0.1", "optimal"),
            ("softmax:1", "softmax:0.25"),
            ("uniform", "uniform"),
        ]
    )
    seeds: int = 5
    iterations: int = 100
    segments: int = 4
    step_size: float = 0.3
    meeting_samples: int = 4000
    n_states: int = 15
    n_actions: int = 4
    branching: int | None = None


@dataclass(eq=False)
class EnvSetup:
    """An MDP with its optimal values and the main ``(behaviour, target)`` pair."""

    tag: str
    mdp: FiniteMDP
    gamma: float
    q_star: np.ndarray
    behaviour: np.ndarray
    target: np.ndarray
    q_target: np.ndarray

    def policies(self, behaviour: str, target: str) -> tuple[np.ndarray, np.ndarray]:
        """Policies from specifications, greedy/epsilon/softmax relative to this setup's ``Q*``."""
        return make_policy(behaviour, self.mdp, self.q_star), make_policy(target, self.mdp, self.q_star)


def env_tag(spec: str) -> str:
    """Short file-name tag of an environment specification (``CliffWalking-v1`` -> ``cliffwalking``)."""
    return spec.split("-v")[0].lower().replace("/", "_")


def build_env(spec: str, config: LabConfig) -> EnvSetup:
    """Build the MDP of ``spec``, its ``Q*`` by value iteration and the main policies."""
    if spec == "random":
        mdp = random_mdp(config.n_states, config.n_actions, seed=config.seed, branching=config.branching)
    else:
        mdp = from_toy_text(spec)
    q_star, _ = value_iteration(mdp, config.gamma)
    behaviour = make_policy(config.behaviour, mdp, q_star)
    target = make_policy(config.target, mdp, q_star)
    return EnvSetup(env_tag(spec), mdp, config.gamma, q_star, behaviour, target, q_pi(mdp, target, config.gamma))


# --------------------------------------------------------------------------------------
# 1. Diagnostics (Figure 3a)
# --------------------------------------------------------------------------------------


def diagnostics_results(setup: EnvSetup) -> dict[str, Any]:
    """
    ``d(s)`` (Eq. 7), ``rho(s, s')``, the action-level TV (Eq. 50) and the behaviour's expectation of each proxy (Eq. 16
    and the coupling proxy) for the main pair, with the summaries the report quotes.

    :return: the summaries, and the arrays ``d``, ``rho``, ``action_tv``, ``paper``, ``coupling``; written, with the
        figure, by :func:`sb3_t4.tabular.report.write_diagnostics`
    """
    mdp, beta, pi = setup.mdp, setup.behaviour, setup.target
    d = state_tv(mdp, beta, pi)
    rho = overlap_matrix(mdp, beta, pi)
    tv_a = action_tv(beta, pi)
    paper = expected_disagreement(beta, pi, "paper")
    coupling = expected_disagreement(beta, pi, "coupling")
    off = ~np.eye(mdp.n_states, dtype=bool)
    tol = 1e-12
    return {
        "d_mean": float(d.mean()),
        "d_max": float(d.max()),
        "d_min": float(d.min()),
        "frac_d_above_0.9": float((d > 0.9).mean()),
        "rho_mean_offdiag": float(rho[off].mean()),
        "frac_rho_below_0.01": float((rho[off] < 0.01).mean()),
        "action_tv_mean": float(tv_a.mean()),
        "paper_mean": float(paper.mean()),
        "coupling_mean": float(coupling.mean()),
        "dpi_holds": bool(np.all(d <= tv_a + tol)),
        "paper_above_tv": bool(np.all(tv_a <= paper + tol)),
        "coupling_equals_tv": float(np.max(np.abs(coupling - tv_a))),
        "paper_overshoot_mean": float((paper - d).mean()),
        "d": d,
        "rho": rho,
        "action_tv": tv_a,
        "paper": paper,
        "coupling": coupling,
    }


# --------------------------------------------------------------------------------------
# 2. Lemma 2 (Figure 3b)
# --------------------------------------------------------------------------------------

#: Illustrative ``(d, rho)`` pairs of Figure 3b.
LEMMA2_PAIRS = [(0.1, 0.1), (0.3, 0.2), (0.5, 0.3), (0.5, 0.05), (0.8, 0.1), (0.2, 0.6)]


def lemma2_results(
    setups: list[EnvSetup], diagnostics: dict[str, dict[str, Any]], t_max: int = 100
) -> tuple[pd.DataFrame, dict[str, Any]]:
    """
    Lemma 2's right-hand side for the illustrative pairs (``LEMMA2_PAIRS``, with ``E[A_1]`` 1 and ``d``) and for
    the measured ``(d, rho)`` of each setup, against the exact left-hand side of the coupled chains, for
    ``t = 1 .. t_max``.

    :param diagnostics: :func:`diagnostics_results` by setup tag
    :return: one row per source, pair and ``t`` (columns ``source``, ``d``, ``rho``, ``E[A_1]``, ``t``, ``rhs``,
        ``lhs``), and the measured summaries by tag; written, with the figure, by
        :func:`sb3_t4.tabular.report.write_lemma2`
    """
    t = np.arange(1, t_max + 1)
    rows = []
    for d, rho in LEMMA2_PAIRS:
        for first in (1.0, d):
            rhs = lemma2_rhs(t, d, rho, first)
            rows += [
                {"source": "illustrative", "d": d, "rho": rho, "E[A_1]": first, "t": k, "rhs": r, "lhs": np.nan}
                for k, r in zip(t, rhs, strict=True)
            ]
    measured: dict[str, Any] = {}
    for setup in setups:
        diag = diagnostics[setup.tag]
        constants = lemma2_constants(diag["d"], diag["rho"])
        chains = CoupledChains.from_mdp(setup.mdp, setup.behaviour, setup.target)
        curve = chains.disagreement_curve(setup.mdp.initial, t_max)
        lhs = np.cumsum(curve) / t
        first = float(curve[0])
        rhs = lemma2_rhs(t, constants["d"], constants["rho"], first)
        rows += [
            {"source": setup.tag, "d": constants["d"], "rho": constants["rho"], "E[A_1]": first, "t": k, "rhs": r, "lhs": left}
            for k, r, left in zip(t, rhs, lhs, strict=True)
        ]
        measured[setup.tag] = {
            **constants,
            "first": first,
            "limit": constants["d"] / (constants["d"] + constants["rho"])
            if constants["d"] + constants["rho"] > 0
            else math.nan,
            "max_gap": float(np.max(lhs - rhs)),
            "holds": bool(np.all(lhs <= rhs + 1e-12)),
            "lhs_final": float(lhs[-1]),
            "rhs_final": float(rhs[-1]),
            "pi_curve": curve,
        }
    return pd.DataFrame(rows), measured


# --------------------------------------------------------------------------------------
# 3. Meeting times, mixing time, Eq. (42)-(43)
# --------------------------------------------------------------------------------------


def meeting_results(
    setup: EnvSetup, config: LabConfig, rng: np.random.Generator
) -> tuple[list[dict[str, Any]], dict[str, Any]]:
    """
    Meeting times (exact and simulated), ``tau_mix`` and Eq. (42)-(43) for every pair of ``config.pairs``.

    :return: one row per pair, and what the figure shows of the main pair (the first one when it is not among them):
        ``pair``, its ``simulated`` meeting times, the ``curve`` ``max_s TV(P_beta^t(s, .), mu_beta)``, ``ET``,
        ``ET_max`` and ``tau``; written by :func:`sb3_t4.tabular.report.write_meeting`
    """
    mdp = setup.mdp
    rows: list[dict[str, Any]] = []
    plot_data: dict[str, Any] = {}
    gammas = sorted({setup.gamma, 0.99})
    for behaviour_spec, target_spec in config.pairs:
        beta, pi = setup.policies(behaviour_spec, target_spec)
        chains = CoupledChains.from_mdp(mdp, beta, pi)
        exact = chains.expected_meeting_times()
        from_initial = float(mdp.initial @ exact) if np.all(np.isfinite(exact[mdp.initial > 0])) else math.inf
        starts = rng.choice(mdp.n_states, size=config.meeting_samples, p=mdp.initial)
        simulated = chains.simulate_meeting_times(starts, rng)
        worst = int(np.argmax(exact))
        simulated_worst = chains.simulate_meeting_times(np.full(max(500, config.meeting_samples // 4), worst), rng)
        k_beta = state_kernel(mdp, beta)
        tau = {eps: mixing_time(k_beta, eps) for eps in (EPS_EQ42, EPS_QUARTER)}
        max_exact = float(np.max(exact))
        d = state_tv(mdp, beta, pi)
        rho = overlap_matrix(mdp, beta, pi)
        constants = lemma2_constants(d, rho)
        pair = f"{behaviour_spec} -> {target_spec}"
        row: dict[str, Any] = {
            "pair": pair,
            "d_max": constants["d"],
            "rho_min": constants["rho"],
            "ET_initial_exact": from_initial,
            "ET_initial_sim": float(simulated.mean()),
            "ET_initial_sim_se": float(simulated.std(ddof=1) / math.sqrt(simulated.size)),
            "ET_max_exact": max_exact,
            "ET_max_sim": float(simulated_worst.mean()),
            "ET_max_state": int(np.arange(mdp.n_states)[worst] if mdp.env_states is None else mdp.env_states[worst]),
            "tau_mix_eps_1/(2e)": tau[EPS_EQ42],
            "tau_mix_eps_1/4": tau[EPS_QUARTER],
            "2e_ET_initial": 2 * math.e * from_initial,
            "2e_ET_max": 2 * math.e * max_exact,
            "eq42_holds_initial": bool(tau[EPS_EQ42] <= 2 * math.e * from_initial),
            "eq42_holds_max": bool(tau[EPS_EQ42] <= 2 * math.e * max_exact),
            "quarter_holds_max": bool(tau[EPS_QUARTER] <= 4 * max_exact),
        }
        for gamma in gammas:
            horizon = discount_horizon(gamma)
            k43 = min(horizon, from_initial)
            k4 = min(horizon, tau[EPS_EQ42])
            suffix = f"_g{gamma:g}"
            row["H" + suffix] = horizon
            row["K43" + suffix] = k43
            row["K4_tau" + suffix] = k4
            survival = chains.survival(mdp.initial, int(min(horizon, 100_000)))
            row["E_min_H_T" + suffix] = float(survival.sum())
            for disagreement in DISAGREEMENTS:
                p = disagreement_probabilities(beta, pi, disagreement)
                row[f"E_Khat_{disagreement}{suffix}"] = expected_truncation_length(mdp, beta, p, horizon)
            row["K43_ge_K4" + suffix] = bool(k43 >= k4)
            for disagreement in DISAGREEMENTS:
                row[f"Khat_{disagreement}_ge_K43" + suffix] = bool(row[f"E_Khat_{disagreement}{suffix}"] >= k43 - 1e-9)
                row[f"Khat_{disagreement}_ge_E_min_H_T" + suffix] = bool(
                    row[f"E_Khat_{disagreement}{suffix}"] >= row["E_min_H_T" + suffix] - 1e-9
                )
        rows.append(row)
        if (behaviour_spec, target_spec) == (config.behaviour, config.target) or not plot_data:
            span = int(min(max(4 * tau[EPS_QUARTER], 50), 5000)) if math.isfinite(tau[EPS_QUARTER]) else 500
            if math.isfinite(max_exact):
                span = int(min(max(span, 1.1 * 2 * math.e * max_exact), 5000))
            plot_data = {
                "pair": pair,
                "simulated": simulated,
                "curve": tv_to_stationary(k_beta, span),
                "ET": from_initial,
                "ET_max": max_exact,
                "tau": tau,
            }
    return rows, plot_data


# --------------------------------------------------------------------------------------
# 4. Exact expected operators and Theorem 1
# --------------------------------------------------------------------------------------


def _operator_variants() -> list[tuple[str, str, str | None, bool]]:
    """(label, registry name, disagreement, use_horizon)."""
    return [
        ("one_step", "one_step", None, True),
        ("nstep", "nstep", None, True),
        ("pql", "pql", None, True),
        ("retrace", "retrace", None, True),
        ("t4[paper]", "t4", "paper", True),
        ("t4[coupling]", "t4", "coupling", True),
        ("t4[paper] Eq.6", "t4", "paper", False),
        ("t4[coupling] Eq.6", "t4", "coupling", False),
    ]


def _spectrum(matrix: np.ndarray) -> dict[str, float]:
    """Spectral radius, largest real part and the largest stable step of ``Q <- Q + alpha (R Q - Q)``.

    The damped iteration has eigenvalues ``1 - alpha (1 - l)``; it converges for every
    ``alpha < min_l 2 (1 - Re l) / |1 - l|^2`` (positive iff every ``Re l < 1``).
    """
    eigenvalues = np.linalg.eigvals(matrix)
    gap = 1.0 - eigenvalues
    with np.errstate(divide="ignore", invalid="ignore"):
        steps = np.where(np.abs(gap) > 0, 2.0 * gap.real / np.abs(gap) ** 2, -np.inf)
    return {
        "spectral_radius": float(np.max(np.abs(eigenvalues))),
        "max_real_eigenvalue": float(np.max(eigenvalues.real)),
        "max_stable_step": float(np.min(steps)),
    }


def operators_frame(setup: EnvSetup, config: LabConfig) -> pd.DataFrame:
    """
    Fixed points, sup-norm moduli, spectral radii and Theorem 1 of the exact expected operators over the grid of
    pairs, discounts, trace decays and cap lengths.

    :return: one row per pair, operator, ``gamma``, ``lambda`` and cap length (column ``cap``); written, with its
        figure, by :func:`sb3_t4.tabular.report.write_operators`
    """
    mdp = setup.mdp
    rows = []
    gammas = sorted(set(config.grid_gammas) | {setup.gamma})
    for behaviour_spec, target_spec in config.pairs:
        for gamma in gammas:
            q_star, _ = value_iteration(mdp, gamma)
            beta = make_policy(behaviour_spec, mdp, q_star)
            pi = make_policy(target_spec, mdp, q_star)
            q_target = q_pi(mdp, pi, gamma)
            scale = max(1.0, float(np.abs(q_target).max()))
            xi = {proxy: max_disagreement(beta, pi, proxy) for proxy in DISAGREEMENTS}
            for lambda_ in config.grid_lambdas:
                for label, name, disagreement, use_horizon in _operator_variants():
                    caps = [1] if name == "one_step" else config.grid_caps
                    if not use_horizon:
                        caps = [math.inf]
                    if name == "nstep" and lambda_ != config.grid_lambdas[0]:
                        continue
                    for cap in caps:
                        op = expected_operator(
                            mdp,
                            name,
                            gamma,
                            beta,
                            pi,
                            lambda_=lambda_,
                            cap_length=cap,
                            disagreement=disagreement or "paper",
                            use_horizon=use_horizon,
                        )
                        try:
                            fixed = op.fixed_point()
                            fp_error = float(np.abs(fixed - q_target).max())
                        except np.linalg.LinAlgError:
                            fp_error = math.nan
                        row = {
                            "pair": f"{behaviour_spec} -> {target_spec}",
                            "operator": label,
                            "gamma": gamma,
                            "lambda": lambda_ if name not in ("one_step", "nstep") else math.nan,
                            "cap": cap,
                            "terms": op.length,
                            "sup_modulus": op.sup_modulus,
                            **_spectrum(op.matrix),
                            "fixed_point_error": fp_error,
                            "fixed_point_rel_error": fp_error / scale,
                            "fixed_point_is_qpi": bool(fp_error <= 1e-8 * scale),
                            "qpi_residual": float(np.abs(op(q_target) - q_target).max()),
                        }
                        if name == "t4":
                            bound = theorem1_bound(gamma, lambda_, xi[disagreement or "paper"])
                            row.update({"xi": xi[disagreement or "paper"], **bound})
                            row["eta_bound_holds"] = bool(op.sup_modulus <= bound["eta"] + 1e-12)
                        rows.append(row)
    return pd.DataFrame(rows)


# --------------------------------------------------------------------------------------
# 5. Sampled policy evaluation (tabular Figure 1b)
# --------------------------------------------------------------------------------------


#: ``(label, registry name, options)`` of the operators of the evaluation experiment, in plot order.
EVALUATION_OPERATORS: tuple[tuple[str, str, dict[str, Any]], ...] = (
    ("one_step", "one_step", {}),
    ("nstep", "nstep", {}),
    ("pql", "pql", {}),
    ("retrace", "retrace", {}),
    ("t4[paper]", "t4", {"disagreement": "paper"}),
    ("t4[coupling]", "t4", {"disagreement": "coupling"}),
)


def evaluation_checkpoints(config: LabConfig) -> list[int]:
    """The sweeps at which the evaluation reads ``Q``: a tenth of ``config.iterations`` and all of them."""
    return sorted({max(1, config.iterations // 10), config.iterations})


def _evaluation_runs(config: LabConfig) -> list[tuple[str, str, dict[str, Any], int]]:
    """``(label, registry name, options, K)`` of every operator of the evaluation at every cap length (one-step once)."""
    runs = [(label, name, options, k) for label, name, options in EVALUATION_OPERATORS for k in config.caps]
    return [run for run in runs if not (run[1] == "one_step" and run[3] != config.caps[0])]


def _sampled_estimates(
    setup: EnvSetup, config: LabConfig, operators: dict[tuple[str, int], TraceOperator]
) -> tuple[dict[tuple[tuple[str, int], int], np.ndarray], dict[tuple[str, int], list[float]]]:
    """
    ``Q`` of every operator after each checkpoint sweep on every seed (``(key, sweep) -> [seeds, S, A]``), and the
    mean effective length ``E`` of its targets in the last sweep of each seed (``key -> [seeds]``).
    """
    mdp, beta, pi = setup.mdp, setup.behaviour, setup.target
    n_states, n_actions = mdp.n_states, mdp.n_actions
    checkpoints = evaluation_checkpoints(config)
    starts_s = np.repeat(np.arange(n_states), n_actions * config.segments)
    starts_a = np.tile(np.repeat(np.arange(n_actions), config.segments), n_states)
    estimates = {(key, c): np.zeros((config.seeds, n_states, n_actions)) for key in operators for c in checkpoints}
    lengths: dict[tuple[str, int], list[float]] = {key: [] for key in operators}
    for seed in range(config.seeds):
        rng = np.random.default_rng([config.seed, seed, 7])
        generator = th.Generator().manual_seed(int(config.seed * 1000 + seed))
        qs = {key: np.zeros((n_states, n_actions)) for key in operators}
        for sweep in range(1, config.iterations + 1):
            segments = sample_segments(mdp, beta, starts_s, starts_a, max(config.caps), rng)
            for (label, cap_length), op in operators.items():
                inputs = operator_inputs(segments.truncated(cap_length), qs[(label, cap_length)], beta, pi)
                targets, used = sampled_targets(op, inputs, generator)
                mean_target = targets.reshape(n_states, n_actions, config.segments).mean(axis=-1)
                qs[(label, cap_length)] += config.step_size * (mean_target - qs[(label, cap_length)])
                if sweep == config.iterations:
                    lengths[(label, cap_length)].append(float(used.mean()))
            if sweep in checkpoints:
                for key in operators:
                    estimates[(key, sweep)][seed] = qs[key]
    return estimates, lengths


def evaluation_frame(setup: EnvSetup, config: LabConfig) -> pd.DataFrame:
    """
    Sampled policy evaluation. Every sweep draws ``config.segments`` behaviour segments of length
    ``max(caps)`` from every pair, computes each operator's targets with ``sb3_t4.operators`` on the
    segments cut to its cap length, and moves ``Q`` a step ``config.step_size`` towards the mean target.
    Bias and variance of ``Q`` against exact ``Q^pi`` are measured across ``config.seeds`` runs at
    two budgets (:func:`evaluation_checkpoints`). One more batch at ``Q = Q^pi`` gives the
    single-backup target spread; the exact fixed-point bias comes from the expected operators.

    :return: one row per operator, cap length (column ``cap``) and budget (``sweeps``); written, with its figure, by
        :func:`sb3_t4.tabular.report.write_evaluation`
    """
    mdp, beta, pi, gamma = setup.mdp, setup.behaviour, setup.target, setup.gamma
    q_target = setup.q_target
    n_states, n_actions = mdp.n_states, mdp.n_actions
    runs = _evaluation_runs(config)
    operators = {(label, k): make_operator(name, gamma, config.lambda_, **options) for label, name, options, k in runs}
    options = {(label, k): dict(o) for label, _, o, k in runs}
    estimates, lengths = _sampled_estimates(setup, config, operators)

    # Single backup at Q = Q^pi: spread of the targets.
    rng = np.random.default_rng([config.seed, 99])
    generator = th.Generator().manual_seed(int(config.seed * 1000 + 999))
    reps = max(32, config.segments * 8)
    starts_s1 = np.repeat(np.arange(n_states), n_actions * reps)
    starts_a1 = np.tile(np.repeat(np.arange(n_actions), reps), n_states)
    segments = sample_segments(mdp, beta, starts_s1, starts_a1, max(config.caps), rng)
    rows = []
    for (label, cap_length), op in operators.items():
        inputs = operator_inputs(segments.truncated(cap_length), q_target, beta, pi)
        targets, _ = sampled_targets(op, inputs, generator)
        target_std = float(targets.reshape(n_states, n_actions, reps).std(axis=-1, ddof=1).mean())
        name = op.name
        exact = expected_operator(mdp, name, gamma, beta, pi, config.lambda_, cap_length, **options[(label, cap_length)])
        try:
            fp_bias = float(np.sqrt(np.mean((exact.fixed_point() - q_target) ** 2)))
        except np.linalg.LinAlgError:
            fp_bias = math.nan
        one_backup_bias = float(np.sqrt(np.mean((exact(q_target) - q_target) ** 2)))
        for budget in evaluation_checkpoints(config):
            values = estimates[((label, cap_length), budget)]
            bias = values.mean(axis=0) - q_target
            variance = values.var(axis=0, ddof=1) if config.seeds > 1 else np.zeros_like(bias)
            for k in config.caps if name == "one_step" else [cap_length]:
                rows.append(
                    {
                        "operator": label,
                        "cap": k,
                        "sweeps": budget,
                        "rms_bias": float(np.sqrt(np.mean(bias**2))),
                        "mean_variance": float(variance.mean()),
                        "rmse": float(np.sqrt(np.mean((values - q_target[None]) ** 2))),
                        "fixed_point_rms_bias": fp_bias,
                        "one_backup_rms_bias_at_qpi": one_backup_bias,
                        "target_std_at_qpi": target_std,
                        "mean_trace_length": float(np.mean(lengths[(label, cap_length)])),
                    }
                )
    return pd.DataFrame(rows).sort_values(["operator", "sweeps", "cap"]).reset_index(drop=True)
