"""
What a run of the tabular lab writes: each section's CSV and figure (``write_<section>``, from the numbers
:mod:`sb3_t4.tabular.experiments` computes) and the Markdown summary. Every statement about a result is computed
from the numbers of that run.
"""

from __future__ import annotations

import math
import os
import platform
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from sb3_t4.operators import discount_horizon
from sb3_t4.reporting import cpu_model, markdown_table, produced_by
from sb3_t4.tabular.experiments import (
    EPS_EQ42,
    EPS_QUARTER,
    EVALUATION_OPERATORS,
    LEMMA2_PAIRS,
    EnvSetup,
    LabConfig,
    evaluation_checkpoints,
)
from sb3_t4.tabular.mdp import FiniteMDP

__all__ = [
    "environment_lines",
    "pyplot",
    "write_diagnostics",
    "write_evaluation",
    "write_lemma2",
    "write_meeting",
    "write_operators",
    "write_summary",
]

#: Plot floors of the log-scale panels (exact zeros occur: nilpotent operators, unbiased fixed points).
FLOOR_MODULUS = 1e-3
FLOOR_ERROR = 1e-16


def pyplot() -> Any:
    """``matplotlib.pyplot`` on the Agg backend (files only, no display)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _grid_values(mdp: FiniteMDP, values: np.ndarray) -> np.ndarray:
    """Place per-live-state values on the environment's grid (NaN on terminal cells)."""
    assert mdp.grid_shape is not None
    grid = np.full(mdp.grid_shape[0] * mdp.grid_shape[1], np.nan)
    grid[mdp.env_states] = values
    return grid.reshape(mdp.grid_shape)


def _fmt(x: float) -> str:
    return "inf" if math.isinf(x) else f"{x:g}"


def _n(x: Any, digits: int = 3) -> str:
    """Compact number formatting for tables (``inf``, ``nan``, booleans, small/large numbers)."""
    if isinstance(x, (bool, np.bool_)):
        return "yes" if x else "no"
    if x is None:
        return "-"
    try:
        value = float(x)
    except (TypeError, ValueError):
        return str(x)
    if math.isnan(value):
        return "-"
    if math.isinf(value):
        return "inf" if value > 0 else "-inf"
    if value == int(value) and abs(value) < 1e6:
        return str(int(value))
    if value != 0 and (abs(value) < 1e-3 or abs(value) >= 1e5):
        return f"{value:.{max(digits - 1, 1)}e}"
    return f"{value:.{digits}g}"


def _table(headers: list[str], rows: list[list[Any]]) -> str:
    return markdown_table(headers, [[v if isinstance(v, str) else _n(v) for v in row] for row in rows])


def environment_lines(blas_threads: str) -> list[str]:
    """Versions and hardware, one Markdown bullet each."""
    import gymnasium
    import matplotlib
    import torch

    from sb3_t4.version import __version__

    return [
        f"- sb3_t4 {__version__}, Python {platform.python_version()}, numpy {np.__version__}, "
        f"torch {torch.__version__}, gymnasium {gymnasium.__version__}, pandas {pd.__version__}, matplotlib "
        f"{matplotlib.__version__}",
        f"- {platform.platform()}; CPU: {cpu_model()}; {os.cpu_count()} logical cores visible; "
        f"BLAS threads: {blas_threads}; torch threads: {torch.get_num_threads()}; no GPU used",
    ]


def _section_setup(setups: list[EnvSetup], config: LabConfig) -> list[str]:
    rows = []
    for s in setups:
        mdp = s.mdp
        rows.append(
            [
                mdp.name,
                mdp.n_states,
                mdp.n_actions,
                mdp.transitions.shape[-1] - mdp.n_states,
                s.gamma,
                discount_horizon(s.gamma),
                float(np.abs(s.q_target).max()),
            ]
        )
    return [
        "## Setup",
        "",
        f"Main pair everywhere: behaviour beta = `{config.behaviour}`, target pi = `{config.target}` (relative to Q* of the "
        f"environment at the run's gamma). Episodic tasks become state chains by restarting from P_0 when an episode ends "
        f"(needed for a stationary distribution); terminal states are not states of the tables. Trace decay lambda = "
        f"{_n(config.lambda_)} for pql, retrace and t4.",
        "",
        _table(["MDP", "live states", "actions", "terminal outcomes", "gamma", "H = ceil(1/(1-gamma))", "max abs Q^pi"], rows),
        "",
    ]


def _section_diagnostics(setups: list[EnvSetup], diagnostics: dict[str, dict[str, Any]]) -> list[str]:
    rows = []
    sentences = []
    for s in setups:
        d = diagnostics[s.tag]
        rows.append(
            [
                s.mdp.name,
                d["d_mean"],
                f"{_n(d['d_min'])} - {_n(d['d_max'])}",
                d["frac_d_above_0.9"],
                d["rho_mean_offdiag"],
                d["frac_rho_below_0.01"],
                d["action_tv_mean"],
                d["paper_mean"],
                d["coupling_mean"],
                d["dpi_holds"],
                d["paper_above_tv"],
            ]
        )
        sentences.append(
            f"- {s.mdp.name}: {100 * d['frac_d_above_0.9']:.0f}% of states have d(s) > 0.9 (max d = {_n(d['d_max'])}) and "
            f"{100 * d['frac_rho_below_0.01']:.0f}% of the off-diagonal pairs have rho(s, s') < 0.01. The paper proxy's mean "
            f"exceeds the exact p of Eq. (7) by {_n(d['paper_overshoot_mean'])} on average; the coupling proxy's mean "
            "equals the "
            f"action-level TV to {_n(d['coupling_equals_tv'])}."
        )
    return [
        "## 1. Disagreement diagnostics (Figure 3a, Eq. 7, 16, 50-52)",
        "",
        "d(s) = TV(P^beta(s,.), P^pi(s,.)) is the exact state-level p of Eq. (7); rho(s,s') = 1 - TV(P^beta(s,.), P^pi(s',.)) "
        "the overlap of Assumption 1 (also the probability that maximally coupled chains at (s, s') meet at the next step). "
        "Means of the proxies are under a ~ beta(.|s).",
        "",
        _table(
            [
                "MDP",
                "mean d",
                "d range",
                "frac d>0.9",
                "mean rho (s!=s')",
                "frac rho<0.01",
                "mean action TV",
                "mean paper proxy",
                "mean coupling proxy",
                "d <= action TV (Eq. 52)",
                "action TV <= paper proxy",
            ],
            rows,
        ),
        "",
        *sentences,
        "",
        "The paper describes Figure 3a (CliffWalking, optimal vs uniform) as large d and near-zero rho across most states. "
        "d(s) can never exceed the action-level TV (Eq. 52 holds at every state above), and the action-level TV of a uniform "
        "behaviour over 4 actions against a deterministic target is exactly 0.75, so d close to 1 is impossible for "
        "that pair; "
        "the rho columns give the overlap between distinct states.",
        "",
        "Figures: " + ", ".join(f"`{s.tag}_fig3a.png`" for s in setups) + "; numbers in `*_state_tv.csv`, `*_overlap.csv`.",
        "",
    ]


def _section_lemma2(setups: list[EnvSetup], lemma2: dict[str, dict[str, Any]], t_max: int = 100) -> list[str]:
    rows = []
    sentences = []
    for s in setups:
        m = lemma2[s.tag]
        rows.append(
            [
                s.mdp.name,
                m["d"],
                m["rho"],
                m["first"],
                m["assumption_holds"],
                m["limit"],
                m["lhs_final"],
                m["rhs_final"],
                m["holds"],
            ]
        )
        if not m["assumption_holds"]:
            why = "rho = 0: some pairs of states cannot reach a common state in one step" if m["rho"] <= 0 else "rho >= 1 - d"
            sentences.append(
                f"- {s.mdp.name}: Assumption 1 fails ({why}); the bound then tends to d/(rho+d) = {_n(m['limit'])} and says "
                f"nothing about meeting. It still holds numerically (largest LHS - RHS over t <= {t_max}: "
                f"{_n(m['max_gap'])})."
            )
        else:
            sentences.append(
                f"- {s.mdp.name}: the assumption holds (d = {_n(m['d'])}, rho = {_n(m['rho'])}) and the bound holds at every "
                f"t <= {t_max} (largest LHS - RHS: {_n(m['max_gap'])}); at t = {t_max} the exact time average is "
                f"{_n(m['lhs_final'])} against a bound of {_n(m['rhs_final'])}."
            )
    return [
        "## 2. Lemma 2 (Figure 3b)",
        "",
        "Measured constants: d = max_s d(s), rho = min over s != s' of rho(s, s'); E[A_1] and the left-hand side "
        f"(1/t) sum_(k<=t) P(S_k^beta != S_k^pi) are exact, from the pair chain of Eq. (27) started at (S_0, S_0), S_0 ~ P_0. "
        f"Values at t = {t_max}:",
        "",
        _table(
            ["MDP", "d", "rho", "E[A_1]", "0<rho<1-d", "limit d/(rho+d)", "exact LHS", "RHS", "LHS <= RHS for all t"], rows
        ),
        "",
        *sentences,
        "- The right-hand side is monotone in t towards d/(rho+d), not towards 0: it decays only when E[A_1] > d/(rho+d) "
        "(solid curves of `fig3b_lemma2.png`, E[A_1] = 1) and rises when E[A_1] < d/(rho+d) (dotted, E[A_1] = d, the value "
        "for two chains started at the same state). A positive limit is an upper bound on the fraction of time the chains "
        "disagree; it implies meeting only when rho > 0.",
        "",
        "Figure: `fig3b_lemma2.png`; numbers in `lemma2.csv`.",
        "",
    ]


def _section_meeting(setups: list[EnvSetup], meeting: dict[str, list[dict[str, Any]]], config: LabConfig) -> list[str]:
    rows = []
    truncation_rows: list[list[Any]] = []
    fails_42 = []
    total_42 = 0
    for s in setups:
        for r in meeting[s.tag]:
            total_42 += 1
            rows.append(
                [
                    s.mdp.name,
                    r["pair"],
                    r["d_max"],
                    r["ET_initial_exact"],
                    f"{_n(r['ET_initial_sim'])} +- {_n(r['ET_initial_sim_se'], 2)}",
                    r["ET_max_exact"],
                    r["tau_mix_eps_1/(2e)"],
                    r["tau_mix_eps_1/4"],
                    r["2e_ET_initial"],
                    r["eq42_holds_initial"],
                    r["eq42_holds_max"],
                ]
            )
            if not r["eq42_holds_max"]:
                fails_42.append(
                    f"{s.mdp.name} `{r['pair']}` (tau_mix = {_n(r['tau_mix_eps_1/(2e)'])} > 2e max_s E[T|s] = "
                    f"{_n(r['2e_ET_max'])})"
                )
            for gamma in sorted({s.gamma, 0.99}):
                g = f"_g{gamma:g}"
                truncation_rows.append(
                    [
                        s.mdp.name,
                        r["pair"],
                        gamma,
                        r["H" + g],
                        r["K43" + g],
                        r["K4_tau" + g],
                        r["E_min_H_T" + g],
                        r["E_Khat_paper" + g],
                        r["E_Khat_coupling" + g],
                        r["K43_ge_K4" + g],
                    ]
                )
    k43_fails = sum(1 for row in truncation_rows if not row[-1])
    same = [row for row in truncation_rows if row[1].split(" -> ")[0] == row[1].split(" -> ")[1]]
    same_policy_note = ""
    if same:
        same_policy_note = (
            " With beta = pi, T = 1 surely, yet the paper proxy gives E[K_hat] from "
            f"{_n(min(r[7] for r in same))} to {_n(max(r[7] for r in same))} (coupling proxy: {_n(max(r[8] for r in same))})."
        )
    paper_short = sum(1 for row in truncation_rows if row[7] < row[6] - 1e-9)
    coupling_short = sum(1 for row in truncation_rows if row[8] < row[6] - 1e-9)
    lines = [
        "## 3. Meeting times, mixing time, Eq. (42) and Eq. (43)",
        "",
        "T = min{t >= 1 : S_t^beta = S_t^pi} for maximally coupled chains (Eq. 27) started at the same state. Exact E[T] by a "
        f"linear solve over the pairs of states, checked against {config.meeting_samples} simulated chains from P_0. "
        "tau_mix(eps) = max_s min{t : TV(P_beta^t(s,.), mu_beta) <= eps} (Eq. 3); eps = 1/(2e) is the threshold behind "
        "Eq. (42) (||P^t - mu|| <~ E[T]/t <= 1/(2e) at t = 2e E[T]), eps = 1/4 the customary one.",
        "",
        _table(
            [
                "MDP",
                "beta -> pi",
                "max d",
                "E[T] exact",
                "E[T] simulated",
                "max_s E[T|s]",
                "tau_mix 1/(2e)",
                "tau_mix 1/4",
                "2e E[T]",
                "Eq. 42 (E[T] from P_0)",
                "Eq. 42 (max_s E[T|s])",
            ],
            rows,
        ),
        "",
        f"Eq. (42) tau_mix <= 2e E[T] holds for {total_42 - len(fails_42)} of {total_42} pairs (using the largest "
        "E[T|s]) and fails for "
        + (", ".join(fails_42) if fails_42 else "none")
        + ". It cannot hold in general: when beta and pi induce the same state kernel the chains meet at t = 1 (T = 1 surely) "
        "whatever the mixing time of P^beta; E[T] measures the disagreement of the two kernels, not the mixing of either.",
        "",
        "Truncation (Eq. 43): K = min(1/(1-gamma), E[T]) with the horizon H = ceil(1/(1-gamma) - 1e-9) of "
        "docs/operators.md; Eq. (4) "
        "asks for K of the order of min(1/(1-gamma), tau_mix) (here tau_mix at eps = 1/(2e)). E[min(H, T)] is exact (the "
        "same functional applied to the true meeting time that T4 applies to its estimate), E[K_hat] is T4's exact expected "
        "truncation length on behaviour trajectories from P_0 x beta with no cap:",
        "",
        _table(
            [
                "MDP",
                "beta -> pi",
                "gamma",
                "H",
                "min(H, E[T]) (Eq. 43)",
                "min(H, tau_mix) (Eq. 4)",
                "E[min(H, T)]",
                "E[K_hat] paper",
                "E[K_hat] coupling",
                "Eq. 43 >= Eq. 4",
            ],
            truncation_rows,
        ),
        "",
        f"- min(H, E[T]) falls below min(H, tau_mix) in {k43_fails} of {len(truncation_rows)} rows: the rule of Eq. (43) "
        "truncates before the mixing time whenever E[T] < tau_mix, which Eq. (42) allows (it only bounds tau_mix by 2e E[T]).",
        f"- T4's expected truncation E[K_hat] is shorter than the true E[min(H, T)] in {paper_short} of "
        f"{len(truncation_rows)} rows "
        f"with the paper proxy and in {coupling_short} with the coupling proxy. The action-level proxies see one step at a "
        "time and cannot follow the state-level coupling." + same_policy_note,
        "",
        "Figures: " + ", ".join(f"`{s.tag}_meeting.png`" for s in setups) + "; numbers in `*_meeting.csv`.",
        "",
    ]
    return lines


def _high_gamma_line(s: EnvSetup, frame: pd.DataFrame) -> str:
    t4_high = frame[frame["operator"].isin(["t4[paper]", "t4[coupling]"]) & (frame["gamma"] >= 0.6)]
    covered = sorted(
        {f"`{r['pair']}` {r['operator']}" for _, r in t4_high[t4_high["conditions_hold"].astype(bool)].iterrows()}
    )
    return (
        f"- {s.mdp.name}: configurations with gamma >= 0.6 where the conditions hold: "
        + (", ".join(covered) if covered else "none")
        + "."
    )


def _fixed_point_row(s: EnvSetup, frame: pd.DataFrame) -> list[Any]:
    off_policy = frame[~frame["pair"].str.split(" -> ").map(lambda p: p[0] == p[1])]
    fp = off_policy.groupby("operator")["fixed_point_rel_error"].agg(["min", "max"])
    return [s.mdp.name] + [
        f"{_n(fp.loc[o, 'min'])} / {_n(fp.loc[o, 'max'])}" if o in fp.index else "-"
        for o in ("one_step", "nstep", "pql", "retrace", "t4[paper]", "t4[coupling]")
    ]


def _theorem_row(s: EnvSetup, frame: pd.DataFrame) -> list[Any]:
    t4 = frame[frame["operator"].isin(["t4[paper]", "t4[coupling]", "t4[paper] Eq.6", "t4[coupling] Eq.6"])]
    hold = t4[t4["conditions_hold"].astype(bool)]
    fail = t4[~t4["conditions_hold"].astype(bool)]
    return [
        s.mdp.name,
        len(t4),
        len(hold),
        int(hold["eta_bound_holds"].astype(bool).sum()),
        float((hold["eta"] - hold["sup_modulus"]).min()) if len(hold) else math.nan,
        float((hold["eta"] - hold["sup_modulus"])[hold["xi"] > 0].min()) if (hold["xi"] > 0).any() else math.nan,
        int((fail["sup_modulus"] < 1).sum()),
        int((fail["spectral_radius"] < 1).sum()),
        int((fail["max_real_eigenvalue"] < 1).sum()),
        len(fail),
    ]


def _key_rows(s: EnvSetup, frame: pd.DataFrame, config: LabConfig) -> list[list[Any]]:
    rows = []
    sub = frame[(frame["pair"] == f"{config.behaviour} -> {config.target}") & (frame["lambda"] == config.lambda_)]
    for gamma in sorted({s.gamma, 0.99}):
        for label in ("retrace", "t4[paper]", "t4[coupling]"):
            part = sub[(sub["operator"] == label) & (sub["gamma"] == gamma)]
            for cap in (2, 5, math.inf):
                row = part[part["cap"] == cap]
                if row.empty:
                    continue
                r = row.iloc[0]
                rows.append(
                    [
                        s.mdp.name,
                        label,
                        gamma,
                        cap,
                        r["terms"],
                        r.get("xi", math.nan),
                        r.get("eta", math.nan),
                        r.get("conditions_hold", "-") if label != "retrace" else "-",
                        r["sup_modulus"],
                        r["spectral_radius"],
                        r["max_stable_step"],
                    ]
                )
    return rows


def _divergence_line(s: EnvSetup, frame: pd.DataFrame) -> str:
    t4h = frame[frame["operator"].isin(["t4[paper]", "t4[coupling]"])]
    unstable = t4h[t4h["spectral_radius"] >= 1.0]
    if not len(unstable):
        return f"- {s.mdp.name}: every T4 configuration has spectral radius < 1."
    worst = unstable.loc[unstable["spectral_radius"].idxmax()]
    damped = int((unstable["max_real_eigenvalue"] < 1).sum())
    return (
        f"- {s.mdp.name}: {len(unstable)} of {len(t4h)} T4 configurations (with the horizon) have spectral "
        "radius >= 1, "
        f"so Q <- R Q diverges from almost every start; the worst is `{worst['pair']}`, {worst['operator']}, gamma = "
        f"{_n(worst['gamma'])}, lambda = {_n(worst['lambda'])}, K = {_n(worst['cap'])}: radius "
        f"{_n(worst['spectral_radius'])}, "
        f"sup modulus {_n(worst['sup_modulus'])}. In {damped} of them every eigenvalue has real part < 1, so a damped "
        f"iteration Q <- Q + alpha (R Q - Q) still converges for small enough alpha (largest stable alpha over those: "
        f"{_n(unstable['max_stable_step'].max())}, smallest: {_n(unstable['max_stable_step'].min())})."
    )


def _section_operators(setups: list[EnvSetup], operators: dict[str, pd.DataFrame], config: LabConfig) -> list[str]:
    fp_rows = [_fixed_point_row(s, operators[s.tag]) for s in setups]
    thm_rows = [_theorem_row(s, operators[s.tag]) for s in setups]
    key_rows = [row for s in setups for row in _key_rows(s, operators[s.tag], config)]
    high_gamma_lines = [_high_gamma_line(s, operators[s.tag]) for s in setups]
    divergent_lines = [_divergence_line(s, operators[s.tag]) for s in setups]
    gammas = ", ".join(_n(g) for g in sorted(set(config.grid_gammas) | {config.gamma}))
    return [
        "## 4. Exact expected operators and Theorem 1",
        "",
        "Each operator's expectation over behaviour segments (and T4's Bernoulli draws) is an affine map R Q = M Q + b over "
        "state-action pairs, built from sub-stochastic kernels and finite sums (see `sb3_t4/tabular/operators.py`); the tests "
        "check it against Monte-Carlo averages of the targets of `sb3_t4.operators`. Grid: pairs "
        + ", ".join(f"`{b} -> {t}`" for b, t in config.pairs)
        + f"; gamma in {{{gammas}}}; lambda in {{{', '.join(_n(x) for x in config.grid_lambdas)}}}; K in "
        f"{{{', '.join(_n(x) for x in config.grid_caps)}}}; the policies are rebuilt from Q* at each gamma of the grid. "
        "`t4` stops its sum at min(K, H); `t4 ... Eq.6` is the untruncated "
        "operator of Eq. (6) that Theorem 1 is about. Sup-norm moduli are ||M||_inf, the exact Lipschitz constant in the "
        "unweighted sup norm that the proof of Theorem 1 uses (Eq. 18-20); the paper's weighted norm ||.||_(inf,p) "
        "is not defined further.",
        "",
        "Fixed points, relative sup error ||Q_fp - Q^pi||_inf / max(1, ||Q^pi||_inf), min / max over the off-policy "
        "pairs of the grid:",
        "",
        _table(["MDP", "one_step", "nstep", "pql", "retrace", "t4[paper]", "t4[coupling]"], fp_rows),
        "",
        "one_step, retrace and t4 (both proxies, every K, with or without the horizon) have Q^pi as their fixed point to "
        "rounding, as the paper says for T4: any trace that depends only on the past gives E[delta_t | s_t, a_t] = 0 at Q^pi. "
        "nstep and pql do not (their fixed points mix in the behaviour policy; they equal Q^pi only when beta = pi or K = 1).",
        "",
        "Theorem 1 over the T4 rows of the grid, with xi = max p(s, a) over the pairs beta can store:",
        "",
        _table(
            [
                "MDP",
                "T4 configs",
                "conditions (Eq. 8) hold",
                "of those ||M|| <= eta",
                "min slack eta - ||M||",
                "min slack, xi > 0",
                "conditions fail: ||M|| < 1",
                "fail: radius < 1",
                "fail: all Re(eig) < 1",
                "conditions fail",
            ],
            thm_rows,
        ),
        "",
        "- Where its conditions hold, the theorem's modulus bounds ||M||_inf in "
        + (
            "every configuration of this grid"
            if all(r[3] == r[2] for r in thm_rows)
            else "only some configurations (see the counts)"
        )
        + " (a slack of 0 to rounding occurs at xi = 0, where T4 is the one-step operator and eta = gamma).",
        "- The conditions are restrictive: gamma < 1/(1+xi) and the paper proxy has xi >= 1 - min over stored pairs of "
        "beta(a|s) >= 1/2 for any behaviour with two or more actions, so gamma < 2/3 is necessary (gamma < 4/7 for a uniform "
        "behaviour over 4 actions); with a deterministic target both proxies give xi = 1, so gamma < 1/2. At gamma = 0.9 "
        "(0.99) it needs xi < 0.111 (0.0101): never the paper proxy, and the coupling proxy only if "
        "pi(a|s) >= 0.889 beta(a|s) (0.99 beta(a|s)) at every stored pair.",
        *high_gamma_lines,
        *divergent_lines,
        "",
        f"Key rows (main pair, lambda = {_n(config.lambda_)}):",
        "",
        _table(
            [
                "MDP",
                "operator",
                "gamma",
                "K",
                "terms",
                "xi",
                "eta",
                "conditions",
                "||M||_inf",
                "spectral radius",
                "max stable alpha",
            ],
            key_rows,
        ),
        "",
        "Figures: " + ", ".join(f"`{s.tag}_contraction.png`" for s in setups) + "; numbers in `*_operators.csv`.",
        "",
    ]


def _section_evaluation(setups: list[EnvSetup], evaluation: dict[str, pd.DataFrame], config: LabConfig) -> list[str]:
    lines = [
        "## 5. Sampled policy evaluation (the tabular counterpart of Figure 1b)",
        "",
        f"Each sweep draws {config.segments} behaviour segments of length {max(config.caps)} from every state-action pair, "
        "computes every operator's targets with `sb3_t4.operators` (the code the deep agents use) on the segments cut to its "
        f"cap K, and moves Q by alpha = {_n(config.step_size)} towards the mean target. Q starts at 0; bias and variance "
        f"across {config.seeds} seeds against exact Q^pi, averaged over pairs, after {config.iterations} sweeps (dotted lines "
        "of the figure: a tenth of that). Fixed-point bias from the exact operators; target std from one batch at Q = Q^pi.",
        "",
    ]
    labels = ["one_step", "nstep", "pql", "retrace", "t4[paper]", "t4[coupling]"]
    for s in setups:
        frame = evaluation[s.tag]
        final = frame[frame["sweeps"] == frame["sweeps"].max()]
        rows = []
        for label in labels:
            part = final[final["operator"] == label].sort_values("cap")
            caps = [1] if label == "one_step" else config.caps
            for cap in caps:
                r = part[part["cap"] == cap]
                if r.empty:
                    continue
                r = r.iloc[0]
                rows.append(
                    [
                        label,
                        cap,
                        r["rms_bias"],
                        r["mean_variance"],
                        r["rmse"],
                        r["fixed_point_rms_bias"],
                        r["target_std_at_qpi"],
                        r["mean_trace_length"],
                    ]
                )
        candidates = final[(final["operator"] == "one_step") | (final["cap"] > 1)]
        best = candidates.loc[candidates["rmse"].idxmin()]
        big = max(config.caps)
        at_big = final[final["cap"] == big].set_index("operator")
        nstep = final[final["operator"] == "nstep"].set_index("cap")["fixed_point_rms_bias"]
        pql = final[final["operator"] == "pql"].set_index("cap")["fixed_point_rms_bias"]
        unbiased = final[final["operator"].isin(["one_step", "retrace", "t4[paper]", "t4[coupling]"])][
            "fixed_point_rms_bias"
        ].max()
        lines += [
            f"### {s.mdp.name}",
            "",
            _table(
                [
                    "operator",
                    "K",
                    "RMS bias",
                    "mean variance",
                    "RMSE",
                    "fixed-point RMS bias",
                    "target std at Q^pi",
                    "mean trace length",
                ],
                rows,
            ),
            "",
            f"- Fixed-point bias: nstep grows from {_n(nstep.get(config.caps[1], math.nan))} (K = {config.caps[1]}) to "
            f"{_n(nstep.get(big, math.nan))} (K = {big}), pql from {_n(pql.get(config.caps[1], math.nan))} to "
            f"{_n(pql.get(big, math.nan))}; "
            f"one_step, retrace and t4 stay below {_n(max(unbiased, 1e-16))}.",
            f"- Lowest RMSE after {int(final['sweeps'].max())} sweeps: {best['operator']} at K = {int(best['cap'])} "
            f"({_n(best['rmse'])}). At K = {big}: "
            + ", ".join(f"{o} {_n(at_big.loc[o, 'rmse'])}" for o in labels if o in at_big.index and o != "one_step")
            + f" (one_step {_n(final[final['operator'] == 'one_step']['rmse'].iloc[0])}).",
            f"- Variance at K = {big}: "
            + ", ".join(f"{o} {_n(at_big.loc[o, 'mean_variance'])}" for o in labels if o in at_big.index and o != "one_step")
            + ".",
            "",
        ]
    lines += ["Figures: " + ", ".join(f"`{s.tag}_bias_variance.png`" for s in setups) + "; numbers in `*_evaluation.csv`.", ""]
    return lines


def _section_notes(results: dict[str, Any], config: LabConfig) -> list[str]:
    diagnostics = results.get("diagnostics", {})
    dpi = all(d["dpi_holds"] for d in diagnostics.values()) if diagnostics else None
    above = all(d["paper_above_tv"] for d in diagnostics.values()) if diagnostics else None
    horizons = ", ".join(
        f"{_n(discount_horizon(g))} at gamma = {_n(g)}" for g in sorted(set(config.grid_gammas) | {config.gamma})
    )
    lines = [
        "## Notes on the contract and the paper",
        "",
        "- Trace product. With docs/operators.md's K_hat = max(1, min(H, T, L)) and T the first j >= 1 with A_j = 0, "
        "the trace c_j is lambda exactly when A_1 = ... = A_j = 1 (A_j included) and j < min(H, L); so prod_(j<=t) c_j = "
        "lambda^t prod_(j<=t) A_j for t < min(H, L), which is Eq. (6), and the expected T4 operator is Retrace with the "
        "Markov trace lambda p(s, a), summed over t < min(K, H).",
        f"- Horizon: H = ceil(1/(1-gamma) - 1e-9): {horizons}. At small gamma it, not the cap, decides T4's length.",
        "- Direction of A_j: the main text's mechanism (A_j = 1: still apart, continue) is the one implemented and analysed "
        "here. With the paper proxy, identical stochastic policies give p = 1 - beta(a|s) > 0, so traces continue although "
        "the chains never disagree; the coupling proxy gives p = 0 and T = 1.",
        "- Eq. (7) is state-level, Eq. (16) action-level. Both proxies are upper bounds on d in mean (Eq. 52 and J.5), "
        "neither estimates it.",
    ]
    if dpi is not None:
        lines.append(
            f"- Measured: d <= action TV at every state of every MDP of this run: {_n(dpi)}; action TV <= mean paper proxy "
            f"everywhere: {_n(above)}."
        )
    lines += [
        "- Theorem 1's conditions exclude gamma = 0.99 unless xi < 1/0.99 - 1 = 0.0101.",
        "- Eq. (42) is derived after dropping 1 - alpha + d/alpha (Appendix I, Step 2, the approximation sign); with "
        "beta = pi it predicts tau_mix <= 2e.",
        "- Table 1's uncorrected and Peng rows have the typos docs/operators.md lists (bootstrap at s_1; missing final "
        "bootstrap); the exact operators here follow docs/operators.md's closed forms.",
        "",
    ]
    return lines


def _section_theorem1_search(out: Path) -> list[str]:
    """
    A summary of the wider Theorem 1 search (:mod:`sb3_t4.tabular.theorem1`) when its ``theorem1_search.csv`` is in
    ``out``: its counts by kind of p, read from that file, and a link to its report.
    """
    path = out / "theorem1_search.csv"
    if not path.is_file():
        return []
    frame = pd.read_csv(path)
    totals = frame.groupby("kind")[["conditions", "violations", "not_contraction"]].sum()
    rows = [[kind, int(r["conditions"]), int(r["violations"]), int(r["not_contraction"])] for kind, r in totals.iterrows()]
    worst = frame.loc[frame["ratio"].idxmax()]
    return [
        "### Theorem 1 beyond this grid",
        "",
        "The grid above has mostly deterministic targets (xi = 1) and gamma >= 0.3. `python -m sb3_t4.tabular.theorem1_report "
        f"--out {out}` searches small random MDPs with stochastic targets, the state-level p of Eq. (7) and both "
        "proxies, over many discounts and trace decays, with the untruncated operator of Eq. (6). Counts over its "
        "instances where Eq. (8) holds (from `theorem1_search.csv`):",
        "",
        _table(["p", "Eq. 8 holds", "||M||_inf > eta", "Eq. 8 holds and ||M||_inf >= 1"], rows),
        "",
        f"Largest ratio ||M||_inf / eta: {_n(float(worst['ratio']))} ({worst['kind']} p, target `{worst['target']}`, "
        f"behaviour `{worst['behaviour']}`, gamma = {_n(float(worst['gamma']))}). Reproducible examples with an "
        "independent recheck, the counts by discount and by pair, and the step of the proof that lets the violations "
        "through: [theorem1.md](theorem1.md).",
        "",
    ]


def _save_figure(fig: Any, path: Path) -> None:
    """Lay out ``fig``, write it to ``path`` at the lab's resolution and free it."""
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    pyplot().close(fig)


def write_summary(
    config: LabConfig,
    results: dict[str, Any],
    out: Path,
    command: str,
    timings: dict[str, float],
    blas_threads: str,
) -> Path:
    """
    Write ``summary.md`` in ``out``.

    :param results: ``setups``, ``diagnostics``, ``lemma2``, ``meeting``, ``operators``, ``evaluation``
    :param command: the command line that produced the run
    :param timings: seconds per section (and ``total``)
    :param blas_threads: how the BLAS thread count was set
    """
    setups: list[EnvSetup] = results["setups"]
    lines = [
        *produced_by("Tabular theory lab: Section 4 diagnostics and exact operators", command),
        *environment_lines(blas_threads),
        f"- runtime: {timings.get('total', math.nan):.1f} s in all ("
        + ", ".join(f"{k} {v:.1f} s" for k, v in timings.items() if k != "total")
        + ")",
        "",
    ]
    lines += _section_setup(setups, config)
    if "diagnostics" in results:
        lines += _section_diagnostics(setups, results["diagnostics"])
    if "lemma2" in results:
        lines += _section_lemma2(setups, results["lemma2"])
    if "meeting" in results:
        lines += _section_meeting(setups, results["meeting"], config)
    if "operators" in results:
        lines += _section_operators(setups, results["operators"], config)
        lines += _section_theorem1_search(out)
    if "evaluation" in results:
        lines += _section_evaluation(setups, results["evaluation"], config)
    lines += _section_notes(results, config)
    path = out / "summary.md"
    path.write_text("\n".join(lines))
    return path


def write_evaluation(setup: EnvSetup, config: LabConfig, frame: pd.DataFrame, out: Path) -> pd.DataFrame:
    """
    Write the sampled evaluation (:func:`~sb3_t4.tabular.experiments.evaluation_frame`) as ``{tag}_evaluation.csv``
    and its figure ``{tag}_bias_variance.png``; return ``frame``.
    """
    frame.to_csv(out / f"{setup.tag}_evaluation.csv", index=False, float_format="%.6g")
    mdp, gamma = setup.mdp, setup.gamma
    checkpoints = evaluation_checkpoints(config)
    plt = pyplot()
    fig, axes = plt.subplots(1, 4, figsize=(19, 4.2))
    labels = [label for label, _, _ in EVALUATION_OPERATORS]
    for i, label in enumerate(labels):
        part = frame[frame["operator"] == label]
        for budget, style in zip(checkpoints, [":", "-"][-len(checkpoints) :], strict=True):
            b = part[part["sweeps"] == budget]
            name = label if style == "-" else None
            axes[0].plot(b["cap"], np.maximum(b["rms_bias"], FLOOR_ERROR), style, marker="o", ms=3, color=f"C{i}", label=name)
            axes[1].plot(
                b["cap"], np.maximum(b["mean_variance"], FLOOR_ERROR), style, marker="o", ms=3, color=f"C{i}", label=name
            )
        b = part[part["sweeps"] == checkpoints[-1]]
        axes[2].plot(b["cap"], np.maximum(b["fixed_point_rms_bias"], FLOOR_ERROR), "o-", ms=3, color=f"C{i}", label=label)
        axes[3].plot(b["cap"], np.maximum(b["target_std_at_qpi"], FLOOR_ERROR), "o-", ms=3, color=f"C{i}", label=label)
    titles = [
        f"RMS bias of Q after {checkpoints[0]} (dotted) / {checkpoints[-1]} sweeps",
        "mean variance of Q across seeds",
        "RMS bias of the exact fixed point",
        "std of one sampled target at Q = Q^pi",
    ]
    for ax, title in zip(axes, titles, strict=True):
        ax.set_xscale("log")
        ax.set_xticks(config.caps)
        ax.set_xticklabels([str(c) for c in config.caps])
        ax.set_xlabel("cap length K")
        ax.set_title(title, fontsize=9)
        ax.set_yscale("log")
    axes[0].legend(fontsize=7)
    fig.suptitle(
        f"{mdp.name}: sampled policy evaluation, beta = {config.behaviour}, pi = {config.target}, gamma = {gamma:g}, "
        f"lambda = {config.lambda_:g} (values floored at {FLOOR_ERROR:g})"
    )
    _save_figure(fig, out / f"{setup.tag}_bias_variance.png")
    return frame


def write_diagnostics(setup: EnvSetup, config: LabConfig, results: dict[str, Any], out: Path) -> dict[str, Any]:
    """
    Write the diagnostics (:func:`~sb3_t4.tabular.experiments.diagnostics_results`) as ``{tag}_state_tv.csv`` and
    ``{tag}_overlap.csv``, and their figure ``{tag}_fig3a.png`` (Figure 3a); return ``results``.
    """
    mdp = setup.mdp
    d, rho, tv_a = results["d"], results["rho"], results["action_tv"]
    paper, coupling = results["paper"], results["coupling"]
    frame = pd.DataFrame(
        {
            "state": np.arange(mdp.n_states),
            "env_state": mdp.env_states,
            "d_eq7": d,
            "action_tv_eq50": tv_a,
            "paper_proxy_mean_eq16": paper,
            "coupling_proxy_mean": coupling,
        }
    )
    frame.to_csv(out / f"{setup.tag}_state_tv.csv", index=False, float_format="%.6g")
    pd.DataFrame(rho, index=mdp.env_states, columns=mdp.env_states).to_csv(
        out / f"{setup.tag}_overlap.csv", float_format="%.6g"
    )

    plt = pyplot()
    fig, axes = plt.subplots(1, 3, figsize=(15, 4.2))
    ax = axes[0]
    if mdp.grid_shape is not None:
        image = ax.imshow(_grid_values(mdp, d), vmin=0, vmax=1, cmap="viridis")
        for (r, c), value in np.ndenumerate(_grid_values(mdp, d)):
            label, color = ("T", "k") if np.isnan(value) else (f"{value:.2f}", "w")
            ax.text(c, r, label, ha="center", va="center", fontsize=6, color=color)
        ax.set_xticks([])
        ax.set_yticks([])
    else:
        image = ax.imshow(d[None, :], vmin=0, vmax=1, cmap="viridis", aspect="auto")
        ax.set_yticks([])
        ax.set_xlabel("state")
    fig.colorbar(image, ax=ax, fraction=0.046)
    ax.set_title("d(s) = TV(P^beta(s,.), P^pi(s,.))")
    ax = axes[1]
    image = ax.imshow(rho, vmin=0, vmax=1, cmap="magma")
    fig.colorbar(image, ax=ax, fraction=0.046)
    ax.set_title("rho(s, s') = 1 - TV(P^beta(s,.), P^pi(s',.))")
    ax.set_xlabel("target-chain state s'")
    ax.set_ylabel("behaviour-chain state s")
    ax = axes[2]
    x = np.arange(mdp.n_states)
    ax.plot(x, d, "o-", ms=3, label="exact p(s), Eq. 7")
    ax.plot(x, tv_a, "s--", ms=3, label="action TV, Eq. 50")
    ax.plot(x, paper, "^-", ms=3, label="E_beta[paper proxy], Eq. 16")
    ax.plot(x, coupling, "x:", ms=4, label="E_beta[coupling proxy]")
    ax.set_ylim(-0.02, 1.02)
    ax.set_xlabel("state")
    ax.set_title("disagreement per state")
    ax.legend(fontsize=7)
    fig.suptitle(f"{mdp.name}: beta = {config.behaviour}, pi = {config.target}")
    _save_figure(fig, out / f"{setup.tag}_fig3a.png")
    return results


def write_lemma2(setups: list[EnvSetup], frame: pd.DataFrame, measured: dict[str, Any], out: Path) -> dict[str, Any]:
    """
    Write Lemma 2's curves (:func:`~sb3_t4.tabular.experiments.lemma2_results`) as ``lemma2.csv`` and their figure
    ``fig3b_lemma2.png`` (Figure 3b); return ``measured``.
    """
    frame.to_csv(out / "lemma2.csv", index=False, float_format="%.6g")
    illustrative = frame[frame["source"] == "illustrative"]
    plt = pyplot()
    fig, axes = plt.subplots(1, 2, figsize=(12, 4.2))
    colors = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    for i, (d, rho) in enumerate(LEMMA2_PAIRS):
        color = colors[i % len(colors)]
        pair = illustrative[(illustrative["d"] == d) & (illustrative["rho"] == rho)]
        solid, dotted = pair[pair["E[A_1]"] == 1.0], pair[pair["E[A_1]"] == d]
        axes[0].plot(solid["t"], solid["rhs"], color=color, label=f"d={d}, rho={rho}")
        axes[0].plot(dotted["t"], dotted["rhs"], color=color, ls=":")
    axes[0].set_xlabel("t")
    axes[0].set_ylabel("RHS of Eq. (12)")
    axes[0].set_title("Lemma 2 bound (solid: E[A_1]=1, dotted: E[A_1]=d)")
    axes[0].legend(fontsize=7)
    for i, setup in enumerate(setups):
        m = measured[setup.tag]
        color = colors[i % len(colors)]
        part = frame[frame["source"] == setup.tag]
        axes[1].plot(part["t"], part["rhs"], color=color, label=f"{setup.tag}: RHS (d={m['d']:.2f}, rho={m['rho']:.2f})")
        axes[1].plot(part["t"], part["lhs"], color=color, ls="--", label=f"{setup.tag}: exact (1/t) sum E[A_k]")
    axes[1].set_xlabel("t")
    axes[1].set_ylim(-0.02, 1.05)
    axes[1].set_title("measured (d, rho): bound vs exact coupled chains")
    axes[1].legend(fontsize=7)
    _save_figure(fig, out / "fig3b_lemma2.png")
    return measured


def write_meeting(setup: EnvSetup, rows: list[dict[str, Any]], plot_data: dict[str, Any], out: Path) -> list[dict[str, Any]]:
    """
    Write the meeting times (:func:`~sb3_t4.tabular.experiments.meeting_results`) as ``{tag}_meeting.csv`` and their
    figure ``{tag}_meeting.png``; return ``rows``.
    """
    pd.DataFrame(rows).to_csv(out / f"{setup.tag}_meeting.csv", index=False, float_format="%.6g")

    plt = pyplot()
    fig, axes = plt.subplots(1, 2, figsize=(12, 4))
    sim = plot_data["simulated"]
    axes[0].hist(sim, bins=min(60, max(10, int(sim.max()))), color="C0", alpha=0.8)
    axes[0].axvline(plot_data["ET"], color="k", ls="--", label=f"exact E[T] = {plot_data['ET']:.2f}")
    axes[0].set_yscale("log")
    axes[0].set_xlabel("meeting time T (both chains from S_0 ~ P_0)")
    axes[0].set_title(f"simulated meeting times, {plot_data['pair']}")
    axes[0].legend(fontsize=8)
    curve = plot_data["curve"]
    axes[1].plot(np.arange(curve.size), curve, label="max_s TV(P_beta^t(s,.), mu_beta)")
    axes[1].axhline(EPS_EQ42, color="C1", ls=":", label="eps = 1/(2e)")
    axes[1].axhline(EPS_QUARTER, color="C2", ls=":", label="eps = 1/4")
    axes[1].axvline(2 * math.e * plot_data["ET"], color="k", ls="--", label="2e E[T] (from P_0)")
    axes[1].axvline(2 * math.e * plot_data["ET_max"], color="gray", ls="--", label="2e max_s E[T|s]")
    axes[1].set_xlabel("t")
    axes[1].set_title(
        f"mixing of P^beta: tau_mix = {_fmt(plot_data['tau'][EPS_EQ42])} (1/(2e)), {_fmt(plot_data['tau'][EPS_QUARTER])} (1/4)"
    )
    axes[1].legend(fontsize=7)
    fig.suptitle(setup.mdp.name)
    _save_figure(fig, out / f"{setup.tag}_meeting.png")
    return rows


def write_operators(setup: EnvSetup, config: LabConfig, frame: pd.DataFrame, out: Path) -> pd.DataFrame:
    """
    Write the exact operators (:func:`~sb3_t4.tabular.experiments.operators_frame`) as ``{tag}_operators.csv`` and
    their figure ``{tag}_contraction.png``; return ``frame``.
    """
    mdp = setup.mdp
    frame.to_csv(out / f"{setup.tag}_operators.csv", index=False, float_format="%.6g")

    plt = pyplot()
    main_pair = f"{config.behaviour} -> {config.target}"
    panel_gammas = sorted({setup.gamma, 0.99})
    fig, axes = plt.subplots(1, len(panel_gammas), figsize=(6.5 * len(panel_gammas), 4.2), squeeze=False)
    caps = [c for c in config.grid_caps]
    positions = np.arange(len(caps))
    for ax, gamma in zip(axes[0], panel_gammas, strict=True):
        sub = frame[(frame["pair"] == main_pair) & (frame["gamma"] == gamma)]
        for i, label in enumerate(["nstep", "pql", "retrace", "t4[paper]", "t4[coupling]"]):
            part = sub[(sub["operator"] == label) & ((sub["lambda"] == config.lambda_) | sub["lambda"].isna())]
            if part.empty:
                continue
            part = part.set_index("cap").reindex(caps)
            ax.plot(positions, np.maximum(part["sup_modulus"], FLOOR_MODULUS), "o-", color=f"C{i}", label=f"{label} ||M||_inf")
            ax.plot(positions, np.maximum(part["spectral_radius"], FLOOR_MODULUS), "x:", color=f"C{i}")
        ax.axhline(1.0, color="k", lw=0.8)
        ax.axhline(gamma, color="gray", ls="--", lw=0.8, label="gamma (one-step)")
        t4_rows = sub[(sub["operator"] == "t4[paper]") & (sub["lambda"] == config.lambda_)]
        if not t4_rows.empty:
            eta = float(t4_rows["eta"].iloc[0])
            status = "conditions hold" if bool(t4_rows["conditions_hold"].iloc[0]) else "conditions fail"
            eta_text = _fmt(round(eta, 3)) if math.isfinite(eta) else "inf"
            title_eta = f"eta(paper xi={float(t4_rows['xi'].iloc[0]):.2f}) = {eta_text} ({status})"
            if math.isfinite(eta) and eta < 10:
                ax.axhline(eta, color="C3", ls="-.", lw=0.8, label="Theorem 1 eta (paper proxy)")
        else:
            title_eta = ""
        ax.set_yscale("log")
        ax.set_xticks(positions)
        ax.set_xticklabels([_fmt(c) for c in caps])
        ax.set_xlabel(f"cap length K (x, dotted: spectral radius; values floored at {FLOOR_MODULUS:g})")
        ax.set_title(f"gamma={gamma:g}, lambda={config.lambda_:g}: {title_eta}", fontsize=9)
        ax.legend(fontsize=7)
    fig.suptitle(f"{mdp.name}: sup-norm modulus of the exact expected operators, {main_pair}")
    _save_figure(fig, out / f"{setup.tag}_contraction.png")
    return frame
