"""Tests of the Theorem 1 search (``sb3_t4.tabular.theorem1``)."""

from __future__ import annotations

import csv
import math
from pathlib import Path

import numpy as np
import pytest

from sb3_t4.tabular import (
    disagreement_probabilities,
    expected_operator,
    greedy_policy,
    max_disagreement,
    random_mdp,
    state_tv,
    theorem1_bound,
    uniform_policy,
    value_iteration,
)
from sb3_t4.tabular.theorem1 import (
    CSV_COLUMNS,
    SearchConfig,
    corrected_eta,
    eta_and_conditions,
    exact_bound,
    instance_arrays,
    reference_disagreement,
    reference_eta,
    reference_modulus,
    reference_xi,
    run_search,
    search_moduli,
)
from sb3_t4.tabular.theorem1_report import write_outputs

REPO = Path(__file__).resolve().parents[1]
STORED_CSV = REPO / "benchmarks" / "tabular" / "theorem1_search.csv"


def _reference(case: tuple[int, int, int, int | None], target: str, behaviour: str, kind: str, gamma: float, lambda_: float):
    mdp, beta, pi, _ = instance_arrays(case, target, behaviour, kind)
    p = reference_disagreement(mdp.continuation, beta, pi, kind)
    modulus, error, _ = reference_modulus(mdp.continuation, beta, pi, p, gamma, lambda_)
    return modulus, error, reference_eta(gamma, lambda_, reference_xi(beta, p, kind))


def test_stored_example_state_level() -> None:
    """A violation of ``benchmarks/tabular/theorem1.md`` with the exact p of Eq. (7), at gamma = 0.9."""
    modulus, error, eta = _reference((2, 4, 0, None), "softmax:0.1", "dirichlet:1", "state", 0.9, 1.0)
    assert error < 1e-12
    assert modulus == pytest.approx(1.001930605, abs=1e-9)
    assert eta == pytest.approx(0.9790573417, abs=1e-9)
    bound = theorem1_bound(0.9, 1.0, 0.0784155290347523)
    assert bound["conditions_hold"]
    assert modulus > 1.0 > eta


def test_stored_csv_rows_recompute() -> None:
    """The smallest stored violation of each kind, recomputed from its parameters by the independent reference."""
    if not STORED_CSV.exists():
        pytest.skip("benchmarks/tabular/theorem1_search.csv not present")
    with open(STORED_CSV, newline="") as handle:
        rows = list(csv.DictReader(handle))
    assert tuple(rows[0]) == CSV_COLUMNS
    checked = 0
    for kind in ("state", "paper", "coupling"):
        violating = [r for r in rows if r["kind"] == kind and int(r["violations"]) > 0]
        assert violating, kind
        row = min(violating, key=lambda r: (int(r["n_states"]) * int(r["n_actions"]), -float(r["ratio"])))
        case = (
            int(row["n_states"]),
            int(row["n_actions"]),
            int(row["seed"]),
            int(row["branching"]) if row["branching"] else None,
        )
        gamma, lambda_ = float(row["gamma"]), float(row["lambda"])
        modulus, error, eta = _reference(case, row["target"], row["behaviour"], kind, gamma, lambda_)
        assert modulus == pytest.approx(float(row["modulus"]), rel=1e-8, abs=error)
        assert eta == pytest.approx(float(row["eta"]), rel=1e-8)
        assert theorem1_bound(gamma, lambda_, float(row["xi"]))["conditions_hold"]
        assert modulus - error > eta
        checked += 1
    assert checked == 3


@pytest.mark.parametrize("kind", ["paper", "coupling"])
def test_search_matches_expected_operator(kind: str) -> None:
    """The search's batched solves against the lab's ``expected_operator`` (Eq. 6: no cap, no horizon)."""
    gammas, lambdas = np.array([0.2, 0.6, 0.95]), np.array([0.3, 1.0])
    for n_states, n_actions, seed, target_spec, behaviour_spec in [
        (2, 3, 4, "softmax:0.5", "dirichlet:1"),
        (4, 2, 1, "greedy", "uniform"),
        (5, 4, 2, "dirichlet:0.3", "eps:0.5"),
    ]:
        mdp, beta, pi, p = instance_arrays((n_states, n_actions, seed, None), target_spec, behaviour_spec, kind)
        ours = search_moduli(mdp, beta, pi, p, gammas, lambdas)
        for g, gamma in enumerate(gammas):
            for j, lambda_ in enumerate(lambdas):
                op = expected_operator(
                    mdp, "t4", gamma, beta, pi, lambda_, cap_length=math.inf, disagreement=kind, use_horizon=False
                )
                assert ours[g, j] == pytest.approx(op.sup_modulus, rel=1e-10)
        assert max_disagreement(beta, pi, kind) == pytest.approx(reference_xi(beta, p, kind))


def test_search_matches_reference_state_level() -> None:
    """The state-level operator (not in ``expected_operator``) against the reference, and p against ``state_tv``."""
    mdp, beta, pi, p = instance_arrays((3, 3, 5, 2), "eps:0.1", "softmax:1", "state")
    d = reference_disagreement(mdp.continuation, beta, pi, "state")
    np.testing.assert_allclose(d, np.repeat(state_tv(mdp, beta, pi)[:, None], 3, axis=1), atol=1e-14)
    np.testing.assert_allclose(p, d, atol=1e-14)
    for kind in ("paper", "coupling"):
        np.testing.assert_allclose(
            reference_disagreement(mdp.continuation, beta, pi, kind), disagreement_probabilities(beta, pi, kind), atol=1e-14
        )
    gammas, lambdas = np.array([0.5, 0.9]), np.array([0.25, 1.0])
    ours = search_moduli(mdp, beta, pi, p, gammas, lambdas)
    for g, gamma in enumerate(gammas):
        for j, lambda_ in enumerate(lambdas):
            modulus, error, _ = reference_modulus(mdp.continuation, beta, pi, d, gamma, lambda_)
            assert ours[g, j] == pytest.approx(modulus, abs=1e-10 + error)


@pytest.mark.parametrize("n_actions", [2, 3, 4])
def test_closed_form_violates_theorem1(n_actions: int) -> None:
    """Deterministic target, uniform behaviour, coupling proxy: ||M|| = gamma (1 + lambda a) / (1 - gamma lambda a)."""
    mdp = random_mdp(3, n_actions, seed=7)
    q_star, _ = value_iteration(mdp, 0.9)
    pi, beta = greedy_policy(q_star), uniform_policy(mdp)
    p = disagreement_probabilities(beta, pi, "coupling")
    a = 1.0 - 1.0 / n_actions
    gamma, lambda_ = 0.05, 1.0
    closed = gamma * (1 + lambda_ * a) / (1 - gamma * lambda_ * a)
    modulus, error, _ = reference_modulus(mdp.continuation, beta, pi, p, gamma, lambda_)
    assert modulus == pytest.approx(closed, abs=1e-12 + error)
    assert search_moduli(mdp, beta, pi, p, np.array([gamma]), np.array([lambda_]))[0, 0] == pytest.approx(closed, rel=1e-12)
    bound = theorem1_bound(gamma, lambda_, max_disagreement(beta, pi, "coupling"))
    assert bound["conditions_hold"]
    assert modulus > bound["eta"] + 1e-3


def test_bounds_agree_with_lab() -> None:
    """The vectorised Eq. (8)/(10) against ``theorem1_bound`` on a grid that crosses the boundaries."""
    rng = np.random.default_rng(3)
    gammas = np.concatenate([rng.uniform(0, 1, 200), [0.5, 1 / 3, 0.25]])
    lambdas = np.concatenate([rng.uniform(0, 1, 200), [1.0, 1.0, 1.0]])
    xis = np.concatenate([rng.uniform(0, 1, 200), [0.0, 1.0, 1.0]])
    eta, lambda_max, conditions = eta_and_conditions(gammas, lambdas, xis)
    for g, lam, xi, e, lm, c in zip(gammas, lambdas, xis, eta, lambda_max, conditions, strict=True):
        lab = theorem1_bound(float(g), float(lam), float(xi))
        assert bool(c) == lab["conditions_hold"]
        assert e == pytest.approx(lab["eta"], rel=1e-14)
        assert (math.isnan(lm) and math.isnan(lab["lambda_max"])) or lm == pytest.approx(lab["lambda_max"], rel=1e-14)


def test_repaired_bounds_hold_on_a_small_search(tmp_path: Path) -> None:
    """Over a small grid, the modulus never exceeds the two repaired bounds; the reports are written."""
    config = SearchConfig(
        n_states=(2, 3),
        n_actions=(2, 3),
        seeds=1,
        branchings=(None,),
        gammas=(0.05, 0.36, 0.9),
        lambdas=(0.5, 1.0),
        targets=("greedy", "softmax:0.5", "dirichlet:0.3"),
        behaviours=("uniform", "dirichlet:1", "complement"),
    )
    result = run_search(config)
    xi = result.xi[..., None, None]
    gammas = np.asarray(config.gammas)[:, None]
    lambdas = np.asarray(config.lambdas)[None, :]
    assert np.all(result.modulus <= corrected_eta(gammas, lambdas, xi) + 1e-10)
    assert np.all(result.modulus <= exact_bound(gammas, lambdas, result.xi_bar[..., None, None]) + 1e-10)
    assert result.arrays["violation"].any()
    csv_path, md_path, _, examples = write_outputs(tmp_path, config, "python -m sb3_t4.tabular.theorem1 --test")
    assert examples and all(ex.reference - ex.error > ex.eta for ex in examples)
    assert "paper line 1174" in md_path.read_text()
    with open(csv_path, newline="") as handle:
        rows = list(csv.DictReader(handle))
    assert sum(int(r["violations"]) for r in rows) == int(result.arrays["violation"].sum())


def test_the_proof_page_states_the_numbers_of_its_closed_form():
    """docs/guide/theorem1_proof.md: the closed form's moduli and bounds as reference_eta and the closed forms give them."""
    page = (REPO / "docs" / "guide" / "theorem1_proof.md").read_text()
    assert "line 1174 bounds it by" in page and "(eta_corrected)" in page and "(eta_exact)" in page
    # a uniform behaviour over two actions (a = 1/2), gamma = 0.05, lambda = 1: ||M|| = gamma (1 + a) / (1 - gamma a)
    assert f"||M||_inf = 0.075 / 0.975 = {0.05 * 1.5 / (1 - 0.025):.10g} > eta = 0.055 / 0.95 = " in page
    assert f"= {reference_eta(0.05, 1.0, 1.0):.10g}" in page
    assert f"Delta_lambda = lambda a gamma C = {0.5 * 0.05 / (1 - 0.05):.4g}" in page
    assert f"lambda gamma^2 / (1 - gamma) = {0.05**2 / (1 - 0.05):.4g}" in page
    assert f"while eta = {reference_eta(0.36, 1.0, 1.0):.4g}: the" in page
