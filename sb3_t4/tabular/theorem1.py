"""
Theorem 1 beyond the lab's grid: a search over small random MDPs for instances where the
conditions of Eq. (8) hold and the exact sup-norm modulus of the untruncated T4 operator
(Eq. 6) exceeds the theorem's ``eta`` (Eq. 10).

For a trace ``c(s, a) = lambda p(s, a)`` that is Markov in the stored pair, the expected T4
operator is affine, ``R Q = M Q + b``, with (flat pairs, ``P`` the ``[S A, S]`` kernel)

    C = gamma P Pi^{beta p lambda},    M = (I - C)^{-1} (gamma P^pi - C),

and ``||M||_inf`` is the exact Lipschitz constant of ``R`` in the sup norm: ``R Q - Q^pi = M (Q - Q^pi)``.
The disagreement probability ``p`` is one of

- ``"state"``: ``p(s, a) = d(s) = TV(P^beta(s, .), P^pi(s, .))``, the exact ``p_i`` of Eq. (7) at ``s_i = s``;
- ``"paper"``: Eq. (16), ``1 - min(beta(a|s), pi(a|s))``;
- ``"coupling"``: ``1 - min(1, pi(a|s) / beta(a|s))``.

``xi`` is the smallest constant the theorem allows, the largest ``p`` the trace can meet
(over the states for ``"state"``, over the pairs with ``beta(a|s) > 0`` for the proxies).

Two computations of ``||M||_inf`` live here and share no code: the search (:func:`run_search`,
batched linear solves of the form above, built with the lab's helpers) and the reference
(:func:`reference_modulus`, the Neumann series ``M = I + sum_t C^t (gamma P^pi - I)`` of Eq. (6)
written from the raw arrays with explicit loops, with a rigorous bound on its truncation error).

This module computes; :mod:`sb3_t4.tabular.theorem1_report` writes ``theorem1_search.csv`` and
``theorem1.md`` (``python -m sb3_t4.tabular.theorem1_report --out benchmarks/tabular``), and the docs page
``docs/guide/theorem1_proof.md`` reads the proof of Theorem 1 against them.
"""

from __future__ import annotations

import itertools
import math
import time
import zlib
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from sb3_t4.tabular.diagnostics import disagreement_probabilities, state_tv
from sb3_t4.tabular.mdp import (
    FiniteMDP,
    greedy_policy,
    make_policy,
    policy_matrix,
    random_mdp,
    uniform_policy,
    value_iteration,
)

__all__ = [
    "ATOL",
    "BEHAVIOURS",
    "CSV_COLUMNS",
    "GAMMAS",
    "KINDS",
    "LAMBDAS",
    "TARGETS",
    "Example",
    "SearchConfig",
    "SearchResult",
    "build_policies",
    "configuration_rows",
    "corrected_eta",
    "counts",
    "disagreement",
    "eta_and_conditions",
    "exact_bound",
    "instance_arrays",
    "operator_matrix",
    "recheck",
    "reference_disagreement",
    "reference_eta",
    "reference_modulus",
    "reference_xi",
    "run_search",
    "search_moduli",
    "select_examples",
    "spectral_radii",
    "tightest",
]

#: Disagreement probabilities searched.
KINDS = ("state", "paper", "coupling")
#: Target policies: ``greedy`` w.r.t. ``Q*``, ``softmax:T`` and ``eps:e`` around ``Q*``, ``dirichlet:c`` random rows.
TARGETS = ("greedy", "softmax:0.1", "softmax:0.5", "softmax:2", "eps:0.1", "eps:0.3", "dirichlet:1", "dirichlet:0.3")
#: Behaviours; ``mix:w`` is ``w pi + (1 - w) uniform``, ``complement`` is uniform over the actions other than
#: the target's most likely one (the first on ties).
BEHAVIOURS = ("uniform", "eps:0.5", "softmax:1", "dirichlet:1", "dirichlet:0.3", "mix:0.9", "complement")
#: Discounts (dense below 1/2, where Eq. 8 can hold with ``xi`` near 1).
GAMMAS = (0.05, 0.1, 0.15, 0.2, 0.25, 0.3, 0.34, 0.36, 0.4, 0.45, 0.5, 0.6, 0.7, 0.8, 0.9, 0.95, 0.99)
#: Trace decays.
LAMBDAS = (0.1, 0.25, 0.5, 0.75, 0.9, 1.0)
#: A computed modulus counts as above ``eta`` only beyond this absolute margin (rounding).
ATOL = 1e-10

#: Columns of ``theorem1_search.csv``: one row per configuration (kind, target, behaviour, gamma) in which Eq. (8)
#: holds for at least one instance, with its counts and its worst instance
#: (see :func:`sb3_t4.tabular.theorem1_report.write_csv`).
CSV_COLUMNS = (
    "kind",
    "target",
    "behaviour",
    "gamma",
    "instances",
    "conditions",
    "violations",
    "not_contraction",
    "n_states",
    "n_actions",
    "seed",
    "branching",
    "lambda",
    "xi",
    "xi_bar",
    "lambda_max",
    "eta",
    "modulus",
    "ratio",
    "eta_corrected",
    "eta_exact",
)


@dataclass
class SearchConfig:
    """
    The search grid. Every random MDP is ``random_mdp(S, A, seed, branching)`` (continuing, so every state is
    reachable and ``d(s)`` needs no restart convention); policies are built from ``Q*`` at ``policy_gamma``.

    :param n_states: numbers of states
    :param n_actions: numbers of actions
    :param seeds: MDP seeds ``0 .. seeds - 1`` for each size
    :param branchings: next-state support sizes (``None``: dense); a support as large as ``S`` is skipped as a
        duplicate of the dense MDP
    :param gammas: discounts
    :param lambdas: trace decays
    :param kinds: disagreement probabilities (:data:`KINDS`)
    :param targets: target specifications (:data:`TARGETS`)
    :param behaviours: behaviour specifications (:data:`BEHAVIOURS`)
    :param policy_gamma: discount of the ``Q*`` the policies are built from
    """

    n_states: tuple[int, ...] = (2, 3, 4, 5, 6)
    n_actions: tuple[int, ...] = (2, 3, 4)
    seeds: int = 5
    branchings: tuple[int | None, ...] = (None, 2)
    gammas: tuple[float, ...] = GAMMAS
    lambdas: tuple[float, ...] = LAMBDAS
    kinds: tuple[str, ...] = KINDS
    targets: tuple[str, ...] = TARGETS
    behaviours: tuple[str, ...] = BEHAVIOURS
    policy_gamma: float = 0.9

    def mdps(self) -> list[tuple[int, int, int, int | None]]:
        """``(S, A, seed, branching)`` of every MDP of the search."""
        cases = []
        for n_states, n_actions, branching, seed in itertools.product(
            self.n_states, self.n_actions, self.branchings, range(self.seeds)
        ):
            if branching is not None and branching >= n_states:
                continue
            cases.append((n_states, n_actions, seed, branching))
        return cases


# --------------------------------------------------------------------------------------
# Policies and disagreement probabilities (search side)
# --------------------------------------------------------------------------------------


def _dirichlet(spec: str, role: int, n_states: int, n_actions: int, seed: int, branching: int | None) -> np.ndarray:
    concentration = float(spec.partition(":")[2])
    key = [seed, n_states, n_actions, 0 if branching is None else branching, role, zlib.crc32(spec.encode())]
    return np.random.default_rng(key).dirichlet(np.full(n_actions, concentration), size=n_states)


def build_policies(
    mdp: FiniteMDP, q_star: np.ndarray, target_spec: str, behaviour_spec: str, seed: int, branching: int | None
) -> tuple[np.ndarray, np.ndarray]:
    """
    The ``(behaviour, target)`` pair of one instance.

    :param mdp: the MDP
    :param q_star: ``[S, A]`` optimal values the policies are built from
    :param target_spec: one of :data:`TARGETS` (or any ``make_policy`` specification, or ``dirichlet:<c>``)
    :param behaviour_spec: one of :data:`BEHAVIOURS` (or as ``target_spec``)
    :param seed: the MDP's seed (Dirichlet rows are drawn from a generator keyed by it, the sizes and the spec)
    :param branching: the MDP's support size (part of the key)
    :return: ``(behaviour, target)``, each ``[S, A]``
    """
    n_states, n_actions = mdp.n_states, mdp.n_actions
    if target_spec.startswith("dirichlet:"):
        target = _dirichlet(target_spec, 0, n_states, n_actions, seed, branching)
    else:
        target = make_policy(target_spec, mdp, q_star)
    name, _, argument = behaviour_spec.partition(":")
    if name == "dirichlet":
        behaviour = _dirichlet(behaviour_spec, 1, n_states, n_actions, seed, branching)
    elif name == "mix":
        weight = float(argument)
        behaviour = weight * target + (1.0 - weight) * uniform_policy(mdp)
    elif name == "complement":
        if n_actions < 2:
            raise ValueError("the complement behaviour needs at least two actions")
        behaviour = 1.0 - greedy_policy(target, atol=0.0)
        behaviour /= behaviour.sum(axis=1, keepdims=True)
    else:
        behaviour = make_policy(behaviour_spec, mdp, q_star)
    return behaviour, target


def disagreement(mdp: FiniteMDP, behaviour: np.ndarray, target: np.ndarray, kind: str) -> tuple[np.ndarray, float, float]:
    """
    T4's disagreement probability of one instance and the constants of the bounds.

    :param kind: ``"state"``, ``"paper"`` or ``"coupling"``
    :return: ``p`` ``[S, A]``, ``xi`` (largest ``p`` the trace can meet) and
        ``xi_bar = max_s sum_a beta(a|s) p(s, a)`` (largest expected ``p`` at a state)
    """
    if kind == "state":
        d = state_tv(mdp, behaviour, target)
        p = np.repeat(d[:, None], mdp.n_actions, axis=1)
        xi = float(d.max())
    else:
        p = disagreement_probabilities(behaviour, target, kind)
        xi = float(p[behaviour > 0].max())
    xi_bar = float((behaviour * p).sum(axis=1).max())
    return p, xi, xi_bar


# --------------------------------------------------------------------------------------
# Bounds
# --------------------------------------------------------------------------------------


def eta_and_conditions(
    gamma: np.ndarray | float, lambda_: np.ndarray | float, xi: np.ndarray | float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """
    Theorem 1 (Eq. 8 and Eq. 10), elementwise with broadcasting.

    :return: ``eta = (gamma + 2 lambda gamma^2 xi^2) / (1 - gamma xi)`` (``inf`` where ``gamma xi >= 1``),
        ``lambda_max = min(1, (1 - gamma (1 + xi)) / (2 gamma^2 xi^2))`` (1 where ``xi = 0``, ``nan`` where the
        discount condition fails) and whether both conditions hold (with ``0 < gamma < 1``)
    """
    gamma, lambda_, xi = np.broadcast_arrays(*(np.asarray(x, dtype=np.float64) for x in (gamma, lambda_, xi)))
    gamma_ok = (gamma > 0) & (gamma < 1) & (gamma < 1.0 / (1.0 + xi))
    with np.errstate(divide="ignore", invalid="ignore"):
        ratio = (1.0 - gamma * (1.0 + xi)) / (2.0 * gamma**2 * xi**2)
        lambda_max = np.where(xi == 0, 1.0, np.minimum(1.0, ratio))
        lambda_max = np.where(gamma_ok, lambda_max, np.nan)
        eta = np.where(gamma * xi < 1, (gamma + 2.0 * lambda_ * gamma**2 * xi**2) / (1.0 - gamma * xi), np.inf)
    conditions = gamma_ok & (lambda_ <= np.where(gamma_ok, lambda_max, -np.inf))
    return eta, lambda_max, conditions


def corrected_eta(gamma: np.ndarray | float, lambda_: np.ndarray | float, xi: np.ndarray | float) -> np.ndarray:
    """
    Eq. (10) with the proof's own steps kept on every term of ``Delta_lambda`` (``t >= 1``):
    ``gamma (1 + 2 lambda xi) / (1 - gamma xi)`` (``inf`` where ``gamma xi >= 1``).
    """
    gamma, lambda_, xi = (np.asarray(x, dtype=np.float64) for x in (gamma, lambda_, xi))
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(gamma * xi < 1, gamma * (1.0 + 2.0 * lambda_ * xi) / (1.0 - gamma * xi), np.inf)


def exact_bound(gamma: np.ndarray | float, lambda_: np.ndarray | float, xi_bar: np.ndarray | float) -> np.ndarray:
    """
    ``gamma (1 + lambda xi_bar) / (1 - gamma lambda xi_bar)``: every row of ``gamma P^pi - C`` has absolute sum
    at most ``gamma (1 + lambda xi_bar)`` and ``||C||_inf <= gamma lambda xi_bar``. Attained when the target
    only takes actions whose traces are 0 and the behaviour's actions all have ``p = 1`` (see ``theorem1.md``).
    """
    gamma, lambda_, xi_bar = (np.asarray(x, dtype=np.float64) for x in (gamma, lambda_, xi_bar))
    return gamma * (1.0 + lambda_ * xi_bar) / (1.0 - gamma * lambda_ * xi_bar)


# --------------------------------------------------------------------------------------
# The search
# --------------------------------------------------------------------------------------


def search_moduli(
    mdp: FiniteMDP,
    behaviour: np.ndarray,
    target: np.ndarray,
    p: np.ndarray,
    gammas: np.ndarray,
    lambdas: np.ndarray,
) -> np.ndarray:
    """
    ``||M||_inf`` of the untruncated T4 operator on a grid, by batched solves ``(I - C) M = gamma P^pi - C``.

    :param behaviour: ``[..., S, A]`` behaviours (a leading batch shape ``L`` shared by ``target`` and ``p``)
    :param target: ``[..., S, A]``
    :param p: ``[..., S, A]`` disagreement probabilities
    :param gammas: ``[G]``
    :param lambdas: ``[K]``
    :return: ``[..., G, K]``
    """
    behaviour, target, p = np.broadcast_arrays(behaviour, target, p)
    batch = behaviour.shape[:-2]
    n = mdp.n_pairs
    flat_b = behaviour.reshape(-1, mdp.n_states, mdp.n_actions)
    flat_t = target.reshape(flat_b.shape)
    flat_p = p.reshape(flat_b.shape)
    kernel = mdp.continuation.reshape(n, mdp.n_states)
    p_pi = np.stack([kernel @ policy_matrix(t) for t in flat_t])  # [L, n, n]
    # [L, n, n], the trace kernel at gamma = lambda = 1
    trace = np.stack([kernel @ policy_matrix(b * q) for b, q in zip(flat_b, flat_p, strict=True)])
    gammas = np.asarray(gammas, dtype=np.float64)
    lambdas = np.asarray(lambdas, dtype=np.float64)
    out = np.empty((flat_b.shape[0], gammas.size, lambdas.size))
    eye = np.eye(n)
    for g, gamma in enumerate(gammas):
        c = gamma * lambdas[None, :, None, None] * trace[:, None]  # [L, K, n, n]
        rhs = gamma * p_pi[:, None] - c
        m = np.linalg.solve(eye - c, rhs)
        out[:, g] = np.abs(m).sum(axis=-1).max(axis=-1)
    return out.reshape(*batch, gammas.size, lambdas.size)


def operator_matrix(
    mdp: FiniteMDP, behaviour: np.ndarray, target: np.ndarray, p: np.ndarray, gamma: float, lambda_: float
) -> np.ndarray:
    """``M = (I - C)^{-1} (gamma P^pi - C)`` of one instance, ``[S A, S A]`` (the search's construction)."""
    kernel = mdp.continuation.reshape(mdp.n_pairs, mdp.n_states)
    c = gamma * lambda_ * kernel @ policy_matrix(behaviour * p)
    return np.linalg.solve(np.eye(mdp.n_pairs) - c, gamma * kernel @ policy_matrix(target) - c)


@dataclass
class SearchResult:
    """
    Everything the search computed, indexed ``[mdp, target, behaviour, kind, gamma, lambda]``.

    :param config: the grid
    :param cases: ``(S, A, seed, branching)`` of each MDP
    :param modulus: ``||M||_inf``
    :param xi: ``[mdp, target, behaviour, kind]``
    :param xi_bar: ``[mdp, target, behaviour, kind]``
    :param min_prob: ``[mdp, target, behaviour]`` smallest entry of the two policies
    :param seconds: wall-clock time of the search
    """

    config: SearchConfig
    cases: list[tuple[int, int, int, int | None]]
    modulus: np.ndarray
    xi: np.ndarray
    xi_bar: np.ndarray
    min_prob: np.ndarray
    seconds: float = 0.0
    arrays: dict[str, np.ndarray] = field(default_factory=dict)

    def __post_init__(self) -> None:
        gammas = np.asarray(self.config.gammas)[:, None]
        lambdas = np.asarray(self.config.lambdas)[None, :]
        xi = self.xi[..., None, None]
        xi_bar = self.xi_bar[..., None, None]
        eta, lambda_max, conditions = eta_and_conditions(gammas, lambdas, xi)
        self.arrays = {
            "eta": eta,
            "lambda_max": lambda_max,
            "conditions": conditions,
            "eta_corrected": np.broadcast_to(corrected_eta(gammas, lambdas, xi), eta.shape),
            "eta_exact": np.broadcast_to(exact_bound(gammas, lambdas, xi_bar), eta.shape),
        }
        self.arrays["violation"] = conditions & (self.modulus > eta + ATOL)

    @property
    def shape(self) -> tuple[int, ...]:
        """Shape of the instance grid."""
        return self.modulus.shape

    def instance(self, index: tuple[int, ...]) -> dict[str, Any]:
        """The parameters and numbers of one instance ``(mdp, target, behaviour, kind, gamma, lambda)``."""
        i, t, b, k, g, j = (int(x) for x in index)
        n_states, n_actions, seed, branching = self.cases[i]
        eta = float(self.arrays["eta"][index])
        modulus = float(self.modulus[index])
        return {
            "kind": self.config.kinds[k],
            "n_states": n_states,
            "n_actions": n_actions,
            "seed": seed,
            "branching": "" if branching is None else branching,
            "target": self.config.targets[t],
            "behaviour": self.config.behaviours[b],
            "gamma": self.config.gammas[g],
            "lambda": self.config.lambdas[j],
            "xi": float(self.xi[i, t, b, k]),
            "xi_bar": float(self.xi_bar[i, t, b, k]),
            "lambda_max": float(self.arrays["lambda_max"][index]),
            "eta": eta,
            "modulus": modulus,
            "ratio": modulus / eta if eta > 0 else math.inf,
            "eta_corrected": float(self.arrays["eta_corrected"][index]),
            "eta_exact": float(self.arrays["eta_exact"][index]),
        }


def _mdp(case: tuple[int, int, int, int | None]) -> FiniteMDP:
    n_states, n_actions, seed, branching = case
    return random_mdp(n_states, n_actions, seed=seed, branching=branching)


def instance_arrays(
    case: tuple[int, int, int, int | None], target_spec: str, behaviour_spec: str, kind: str, policy_gamma: float = 0.9
) -> tuple[FiniteMDP, np.ndarray, np.ndarray, np.ndarray]:
    """
    Rebuild one instance from its parameters.

    :param case: ``(S, A, seed, branching)``
    :return: the MDP, the behaviour, the target and ``p``
    """
    _, _, seed, branching = case
    mdp = _mdp(case)
    q_star, _ = value_iteration(mdp, policy_gamma)
    behaviour, target = build_policies(mdp, q_star, target_spec, behaviour_spec, seed, branching)
    p, _, _ = disagreement(mdp, behaviour, target, kind)
    return mdp, behaviour, target, p


def run_search(config: SearchConfig | None = None, progress: bool = False) -> SearchResult:
    """
    Compute ``||M||_inf``, ``xi`` and ``xi_bar`` on every instance of ``config``.

    :param progress: print a line per MDP size
    """
    config = config or SearchConfig()
    start = time.perf_counter()
    cases = config.mdps()
    shape = (len(cases), len(config.targets), len(config.behaviours), len(config.kinds))
    modulus = np.empty((*shape, len(config.gammas), len(config.lambdas)))
    xi = np.empty(shape)
    xi_bar = np.empty(shape)
    min_prob = np.empty(shape[:3])
    last_size = None
    for i, case in enumerate(cases):
        n_states, n_actions, seed, branching = case
        if progress and (n_states, n_actions) != last_size:
            last_size = (n_states, n_actions)
            print(f"  S={n_states} A={n_actions} ({time.perf_counter() - start:.1f} s)", flush=True)
        mdp = _mdp(case)
        q_star, _ = value_iteration(mdp, config.policy_gamma)
        behaviours = np.empty((*shape[1:], n_states, n_actions))
        targets = np.empty_like(behaviours)
        ps = np.empty_like(behaviours)
        for t, b in itertools.product(range(shape[1]), range(shape[2])):
            beta, pi = build_policies(mdp, q_star, config.targets[t], config.behaviours[b], seed, branching)
            min_prob[i, t, b] = min(beta.min(), pi.min())
            for k, kind in enumerate(config.kinds):
                p, xi[i, t, b, k], xi_bar[i, t, b, k] = disagreement(mdp, beta, pi, kind)
                behaviours[t, b, k], targets[t, b, k], ps[t, b, k] = beta, pi, p
        modulus[i] = search_moduli(mdp, behaviours, targets, ps, np.asarray(config.gammas), np.asarray(config.lambdas))
    return SearchResult(config, cases, modulus, xi, xi_bar, min_prob, seconds=time.perf_counter() - start)


# --------------------------------------------------------------------------------------
# The independent reference
# --------------------------------------------------------------------------------------


def reference_disagreement(kernel: np.ndarray, behaviour: np.ndarray, target: np.ndarray, kind: str) -> np.ndarray:
    """
    ``p`` ``[S, A]`` from the raw arrays, with loops (no lab helper).

    :param kernel: ``[S, A, S]`` continuation kernel
    :param kind: ``"state"`` (Eq. 7), ``"paper"`` (Eq. 16) or ``"coupling"``
    """
    n_states, n_actions = behaviour.shape
    p = np.zeros((n_states, n_actions))
    for s in range(n_states):
        for a in range(n_actions):
            if kind == "state":
                overlap = 0.0
                for y in range(kernel.shape[2]):
                    to_beta = sum(behaviour[s, b] * kernel[s, b, y] for b in range(n_actions))
                    to_pi = sum(target[s, b] * kernel[s, b, y] for b in range(n_actions))
                    overlap += min(to_beta, to_pi)
                p[s, a] = 1.0 - overlap
            elif kind == "paper":
                p[s, a] = min(1.0, max(0.0, 1.0 - min(behaviour[s, a], target[s, a])))
            elif kind == "coupling":
                p[s, a] = 1.0 - min(1.0, target[s, a] / behaviour[s, a]) if behaviour[s, a] > 0 else 0.0
            else:
                raise ValueError(f"unknown kind {kind!r}")
    return p


def reference_modulus(
    kernel: np.ndarray,
    behaviour: np.ndarray,
    target: np.ndarray,
    p: np.ndarray,
    gamma: float,
    lambda_: float,
    tol: float = 1e-13,
    max_terms: int = 1_000_000,
) -> tuple[float, float, int]:
    """
    ``||M||_inf`` of Eq. (6) untruncated, by its Neumann series ``M = I + sum_{t >= 0} C^t D`` with
    ``D[(s, a), (y, b)] = gamma P(y|s, a) pi(b|y) - 1{(s, a) = (y, b)}`` (the TD error's dependence on ``Q``) and
    ``C[(s, a), (y, b)] = gamma P(y|s, a) beta(b|y) lambda p(y, b)`` (one more step of the trace), built entry by
    entry from the arrays.

    The series stops after ``T`` terms once ``q^T ||D|| / (1 - q) <= tol`` with ``q = ||C||_inf``: this bounds
    ``||M - M_T||_inf`` and hence the error of the returned modulus (plus rounding, ``~1e-15`` per term).

    :param kernel: ``[S, A, S]`` continuation kernel
    :param behaviour: ``[S, A]``
    :param target: ``[S, A]``
    :param p: ``[S, A]`` disagreement probabilities
    :return: the modulus, the bound on its truncation error and ``T``
    :raises ValueError: if ``||C||_inf >= 1`` (the bound on the tail does not apply)
    """
    n_states, n_actions = behaviour.shape
    n = n_states * n_actions
    d = np.zeros((n, n))
    c = np.zeros((n, n))
    for s, a, y, b in itertools.product(range(n_states), range(n_actions), range(n_states), range(n_actions)):
        row, col = s * n_actions + a, y * n_actions + b
        d[row, col] = gamma * kernel[s, a, y] * target[y, b] - (1.0 if row == col else 0.0)
        c[row, col] = gamma * kernel[s, a, y] * behaviour[y, b] * lambda_ * p[y, b]
    q = float(np.abs(c).sum(axis=1).max())
    if q >= 1.0:
        raise ValueError(f"||C||_inf = {q} >= 1")
    norm_d = float(np.abs(d).sum(axis=1).max())
    total = np.eye(n)
    term = d.copy()
    terms = 0
    tail = norm_d / (1.0 - q)
    while tail > tol and terms < max_terms:
        total += term
        term = c @ term
        terms += 1
        tail = q**terms * norm_d / (1.0 - q)
    return float(np.abs(total).sum(axis=1).max()), tail + 1e-15 * (terms + 1), terms


# --------------------------------------------------------------------------------------
# What the report reads (written by sb3_t4.tabular.theorem1_report)
# --------------------------------------------------------------------------------------


@dataclass
class Example:
    """
    A violating instance rechecked with the reference.

    :param index: its index in the search
    :param row: the instance (:meth:`SearchResult.instance`)
    :param reference: modulus from :func:`reference_modulus`
    :param error: its truncation-error bound
    :param terms: series terms used
    :param eta: Eq. (10) recomputed from the reference ``p``
    :param spectral_radius: of ``M``
    :param arrays: ``kernel``, ``behaviour``, ``target``, ``p``
    :param rounded: modulus and ``eta`` of the arrays rounded to 6 significant digits (rows renormalised)
    """

    index: tuple[int, ...]
    row: dict[str, Any]
    reference: float
    error: float
    terms: int
    eta: float
    spectral_radius: float
    arrays: dict[str, np.ndarray]
    rounded: tuple[float, float]


def reference_xi(behaviour: np.ndarray, p: np.ndarray, kind: str) -> float:
    """Largest ``p`` the trace can meet: over the states (``"state"``) or the pairs with ``beta(a|s) > 0``."""
    if kind == "state":
        return float(p.max())
    return float(max(p[s, a] for s, a in zip(*np.nonzero(behaviour > 0), strict=True)))


def reference_eta(gamma: float, lambda_: float, xi: float) -> float:
    """Eq. (10), written again: ``gamma / (1 - gamma xi) + 2 lambda gamma^2 xi^2 / (1 - gamma xi)``."""
    return gamma / (1.0 - gamma * xi) + 2.0 * lambda_ * gamma**2 * xi**2 / (1.0 - gamma * xi)


def _round6(x: np.ndarray) -> np.ndarray:
    out = np.array([float(f"{v:.6g}") for v in np.asarray(x).ravel()]).reshape(np.shape(x))
    return out / out.sum(axis=-1, keepdims=True)


def recheck(result: SearchResult, index: tuple[int, ...]) -> Example:
    """Rebuild an instance from its parameters and recompute its modulus and ``eta`` with the reference."""
    row = result.instance(index)
    kind = str(row["kind"])
    case = result.cases[index[0]]
    mdp, behaviour, target, p_search = instance_arrays(case, str(row["target"]), str(row["behaviour"]), kind)
    kernel = mdp.continuation
    gamma, lambda_ = float(row["gamma"]), float(row["lambda"])
    p = reference_disagreement(kernel, behaviour, target, kind)
    reference, error, terms = reference_modulus(kernel, behaviour, target, p, gamma, lambda_)
    eta = reference_eta(gamma, lambda_, reference_xi(behaviour, p, kind))
    radius = float(np.max(np.abs(np.linalg.eigvals(operator_matrix(mdp, behaviour, target, p_search, gamma, lambda_)))))
    r_kernel, r_beta, r_pi = _round6(kernel), _round6(behaviour), _round6(target)
    r_p = reference_disagreement(r_kernel, r_beta, r_pi, kind)
    r_modulus = reference_modulus(r_kernel, r_beta, r_pi, r_p, gamma, lambda_)[0]
    r_eta = reference_eta(gamma, lambda_, reference_xi(r_beta, r_p, kind))
    arrays = {"kernel": kernel, "behaviour": behaviour, "target": target, "p": p}
    return Example(tuple(index), row, reference, error, terms, eta, radius, arrays, (r_modulus, r_eta))


#: "Well spread" pairs: every action has at least this probability under both policies.
SPREAD = 0.05


def select_examples(result: SearchResult) -> list[tuple[int, ...]]:
    """
    Indices of a few violations per kind: the one in the smallest MDP (fewest pairs, then fewest states, then the
    largest ``modulus / eta``), the one in the smallest MDP whose policies are the most spread (largest smallest
    action probability), the one at the largest discount, the largest ``modulus / eta`` and the largest modulus.
    """
    violation = result.arrays["violation"]
    ratio_all = result.modulus / result.arrays["eta"]
    pairs = np.array([s * a for s, a, _, _ in result.cases])
    states = np.array([s for s, _, _, _ in result.cases])
    chosen: list[tuple[int, ...]] = []
    for k in range(len(result.config.kinds)):
        where = np.argwhere(violation[:, :, :, k])
        if where.size == 0:
            continue
        where = np.insert(where, 3, k, axis=1)
        ratio = ratio_all[tuple(where.T)]
        modulus = result.modulus[tuple(where.T)]
        order = np.lexsort((-ratio, states[where[:, 0]], pairs[where[:, 0]]))
        picks = [order[0]]
        spread = result.min_prob[where[:, 0], where[:, 1], where[:, 2]]
        order = np.lexsort((-ratio, -spread, states[where[:, 0]], pairs[where[:, 0]]))
        picks.append(order[0])
        top_gamma = np.flatnonzero(where[:, 4] == where[:, 4].max())
        picks.append(top_gamma[np.argmax(ratio[top_gamma])])
        picks += [int(np.argmax(ratio)), int(np.argmax(modulus))]
        for pick in picks:
            index = tuple(int(v) for v in where[pick])
            if index not in chosen:
                chosen.append(index)
    return chosen


def configuration_rows(result: SearchResult) -> list[dict[str, Any]]:
    """
    One row per configuration (kind, target, behaviour, gamma) in which Eq. (8) holds for at least one instance:
    ``instances`` (MDPs times decays), ``conditions`` (Eq. 8 holds), ``violations`` (and ``||M|| > eta``),
    ``not_contraction`` (Eq. 8 holds and ``||M|| >= 1``), then the instance with the largest ``modulus / eta`` among
    those where Eq. (8) holds (a violation whenever ``violations > 0``).
    """
    conditions = result.arrays["conditions"]
    violation = result.arrays["violation"]
    ratio = np.where(conditions, result.modulus / result.arrays["eta"], -np.inf)
    rows = []
    _, n_t, n_b, n_k, n_g, _ = result.shape
    for k, t, b, g in itertools.product(range(n_k), range(n_t), range(n_b), range(n_g)):
        cond = conditions[:, t, b, k, g]
        if not cond.any():
            continue
        block = ratio[:, t, b, k, g]
        i, j = np.unravel_index(int(np.argmax(block)), block.shape)
        worst = result.instance((int(i), t, b, k, g, int(j)))
        row = {name: worst[name] for name in ("kind", "target", "behaviour", "gamma")}
        row |= {
            "instances": int(cond.size),
            "conditions": int(cond.sum()),
            "violations": int(violation[:, t, b, k, g].sum()),
            "not_contraction": int((cond & (result.modulus[:, t, b, k, g] >= 1.0)).sum()),
        }
        row |= {name: worst[name] for name in CSV_COLUMNS if name not in row}
        rows.append(row)
    return rows


def counts(result: SearchResult) -> dict[str, dict[str, float]]:
    """
    Per kind and ``"all"``: instances, Eq. (8) holds, violations (also among the pairs where every action has
    probability at least :data:`SPREAD` under both policies, and at ``gamma >= 0.6``), Eq. (8) holds with
    ``||M|| >= 1``, the largest ``modulus / eta`` and modulus under Eq. (8), the smallest slack ``eta - ||M||`` of a
    non-violating instance with ``xi > 0``, and the violations and smallest slack of the two repaired bounds (over all
    instances, Eq. 8 or not).
    """
    conditions = result.arrays["conditions"]
    violation = result.arrays["violation"]
    eta = result.arrays["eta"]
    slack = eta - result.modulus
    xi_positive = np.broadcast_to((result.xi > 0)[..., None, None], slack.shape)
    full = np.broadcast_to((result.min_prob >= SPREAD)[:, :, :, None, None, None], slack.shape)
    high = np.broadcast_to((np.asarray(result.config.gammas) >= 0.6)[:, None], slack.shape)
    exact = result.arrays["eta_exact"]
    corrected = result.arrays["eta_corrected"]
    table: dict[str, dict[str, float]] = {}
    for k in [*range(len(result.config.kinds)), None]:
        select = (slice(None),) * 3 + (slice(None) if k is None else slice(k, k + 1),)
        cond, viol, mod = conditions[select], violation[select], result.modulus[select]
        ok = cond & ~viol & xi_positive[select]
        table["all" if k is None else result.config.kinds[k]] = {
            "instances": float(cond.size),
            "conditions": float(cond.sum()),
            "violations": float(viol.sum()),
            "violations_full": float((viol & full[select]).sum()),
            "conditions_full": float((cond & full[select]).sum()),
            "violations_high": float((viol & high[select]).sum()),
            "conditions_high": float((cond & high[select]).sum()),
            "not_contraction": float((cond & (mod >= 1.0)).sum()),
            "min_slack": float(slack[select][ok].min()) if ok.any() else math.nan,
            "max_ratio": float((mod / eta[select])[cond].max()) if cond.any() else math.nan,
            "max_modulus": float(mod[cond].max()) if cond.any() else math.nan,
            "exact_violations": float((mod > exact[select] + ATOL).sum()),
            "exact_min_slack": float((exact[select] - mod).min()),
            "corrected_violations": float((mod > corrected[select] + ATOL).sum()),
            "corrected_min_slack": float((corrected[select] - mod).min()),
        }
    return table


def tightest(result: SearchResult) -> tuple[int, ...]:
    """Index of the instance with the smallest slack ``eta - ||M||_inf`` where Eq. (8) holds, ``xi > 0`` and no violation."""
    ok = result.arrays["conditions"] & ~result.arrays["violation"] & (result.xi > 0)[..., None, None]
    slack = np.where(ok, result.arrays["eta"] - result.modulus, np.inf)
    return tuple(int(x) for x in np.unravel_index(int(np.argmin(slack)), slack.shape))


def spectral_radii(result: SearchResult, mask: np.ndarray) -> np.ndarray:
    """Spectral radius of ``M`` at every instance of ``mask`` (rebuilt with the search's construction)."""
    radii = []
    cache: dict[tuple[int, int, int, int], tuple[FiniteMDP, np.ndarray, np.ndarray, np.ndarray]] = {}
    for index in np.argwhere(mask):
        i, t, b, k, g, j = (int(x) for x in index)
        if (i, t, b, k) not in cache:
            cache[(i, t, b, k)] = instance_arrays(
                result.cases[i], result.config.targets[t], result.config.behaviours[b], result.config.kinds[k]
            )
        mdp, behaviour, target, p = cache[(i, t, b, k)]
        m = operator_matrix(mdp, behaviour, target, p, result.config.gammas[g], result.config.lambdas[j])
        radii.append(float(np.max(np.abs(np.linalg.eigvals(m)))))
    return np.array(radii)


if __name__ == "__main__":  # the command line lives with the report writing
    raise SystemExit(
        "python -m sb3_t4.tabular.theorem1: this module only computes; the search and its report are "
        "python -m sb3_t4.tabular.theorem1_report (--out, --seeds)"
    )
