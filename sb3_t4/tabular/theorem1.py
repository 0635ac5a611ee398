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

Run ``python -m sb3_t4.tabular.theorem1 --out benchmarks/tabular`` to write
``theorem1_search.csv`` and ``theorem1.md``.
"""

from __future__ import annotations

import argparse
import csv
import itertools
import math
import platform
import shlex
import sys
import time
import zlib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from sb3_t4.reporting import produced_by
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
    "QUOTES",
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
    "main",
    "markdown_section",
    "operator_matrix",
    "recheck",
    "reference_disagreement",
    "reference_eta",
    "reference_modulus",
    "reference_xi",
    "run_search",
    "search_moduli",
    "select_examples",
    "write_csv",
    "write_outputs",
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
#: holds for at least one instance, with its counts and its worst instance (see :func:`write_csv`).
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

    def instance(self, index: tuple[int, ...]) -> dict[str, object]:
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
# Reports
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
    row: dict[str, object]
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


def configuration_rows(result: SearchResult) -> list[dict[str, object]]:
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
        worst = result.instance((i, t, b, k, g, j))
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


def write_csv(result: SearchResult, path: Path | str) -> int:
    """
    Write ``theorem1_search.csv``: the rows of :func:`configuration_rows`, columns :data:`CSV_COLUMNS`
    (``branching`` empty = dense; ``ratio = modulus / eta``; ``eta_corrected`` of :func:`corrected_eta`;
    ``eta_exact`` of :func:`exact_bound`; floats with 10 significant digits).

    :return: the number of rows
    """
    rows = configuration_rows(result)
    with open(path, "w", newline="") as handle:
        writer = csv.writer(handle, lineterminator="\n")
        writer.writerow(CSV_COLUMNS)
        for row in rows:
            writer.writerow([f"{row[c]:.10g}" if isinstance(row[c], float) else row[c] for c in CSV_COLUMNS])
    return len(rows)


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


def _fmt(x: float) -> str:
    return str(x) if math.isinf(x) or math.isnan(x) else f"{x:.4g}"


def _describe(row: dict[str, object]) -> str:
    branching = row["branching"] or "dense"
    return (
        f"{row['kind']}, S = {row['n_states']}, A = {row['n_actions']}, seed {row['seed']}, branching {branching}, "
        f"`{row['target']}` target, `{row['behaviour']}` behaviour, gamma = {row['gamma']}, lambda = {row['lambda']}"
    )


def _matrix(x: np.ndarray) -> str:
    return "[" + ", ".join("[" + ", ".join(f"{v:.6g}" for v in row) + "]" for row in x) + "]"


def _spectral_radii(result: SearchResult, mask: np.ndarray) -> np.ndarray:
    """Spectral radius of ``M`` at every instance of ``mask`` (rebuilt with the search's construction)."""
    radii = []
    cache: dict[tuple[int, int, int], tuple[FiniteMDP, np.ndarray, np.ndarray, np.ndarray]] = {}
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


#: Quotations of the paper (Appendix E), verbatim up to whitespace.
QUOTES = {
    "eq18": r"$\|\mathcal{R}Q - \mathcal{R}Q'\|_\infty \leq \kappa \|Q - Q'\|_\infty, \quad \kappa < 1. \quad (18)$",
    "eq19": r"$\kappa := \sum_{y,b} |w_{y,b}|, \quad (19)$",
    "norm": r"where  $\|\cdot\|_{\infty,p}$  denotes the supremum norm weighted by  $p$",
    "negative": (
        r"However, in our setting, sub-convexity does not hold in general due to the possibility of negative "
        r"weights (when  $\pi(b|s_t) < \lambda \beta(b|s_t) d$ )."
    ),
    "delta": (
        r"$\Delta_\lambda := \sum_{t \geq 1} \gamma^t \xi^{t-1} \sum_{b \in \mathcal{N}_t} "
        r"(\lambda \beta(b \mid s_t) p_t - \pi(b \mid s_t))$"
    ),
    "bound": (
        r"$\Delta_\lambda \leq \lambda \sum_{t \geq 2} \gamma^t \xi^{t-1} = \lambda \gamma \xi (C - 1) "
        r"= \frac{\lambda \gamma^2 \xi^2}{1 - \gamma \xi}.$"
    ),
    "combined": (
        r"$\|\mathcal{R}Q - Q^\pi\|_\infty \leq \gamma C + 2 \lambda \gamma \xi (C - 1) "
        r"= \frac{\gamma}{1 - \gamma \xi} + \frac{2 \lambda \gamma^2 \xi^2}{1 - \gamma \xi}.$"
    ),
}

_ANALYSIS = """## Where the proof of Theorem 1 lets this through

Theorem 1 bounds ||R Q - Q^pi|| by eta ||Q - Q^pi||. Since R Q - Q^pi = M (Q - Q^pi), the smallest such constant in
the sup norm is ||M||_inf, and the proof (Appendix E) works in exactly that norm:

> @eq18@

(paper line 1117) and

> @eq19@

(paper line 1124). The theorem's statement speaks of another norm (paper line 223: "@norm@"), but that weighting is
defined nowhere and never used in the proof.

The steps up to paper line 1161 are valid upper bounds (with p_t read as p(s_t, b) inside the sums). Line 1166
defines

> @delta@

a sum that starts at t = 1, and line 1174 bounds it by

> @bound@

This is the step that fails:

1. The right-hand side sums over t >= 2: the t = 1 term, gamma sum_{b in N_1} (lambda beta(b|s_1) p_1 - pi(b|s_1)),
   is dropped. It is not zero in general: N_1 is non-empty whenever pi(b|s_1) < lambda beta(b|s_1) p(s_1, b) for some
   b, the negative weights that the proof itself points out (paper lines 1112-1113, "@negative@"). Nothing excludes
   them at t = 1: in line 1094 the first trace c_1 multiplies Delta Q(s_1, a_1) just as the later traces multiply the
   later terms.
2. For each t, sum_{b in N_t} (lambda beta(b|s_t) p_t - pi(b|s_t)) <= lambda sum_b beta(b|s_t) p_t <= lambda xi, so the
   t-th term is at most lambda gamma^t xi^t, and Delta_lambda <= lambda gamma xi C. The printed chain bounds the t-th
   term by lambda gamma^t xi^(t-1) instead and equates the sum over t >= 2 with lambda gamma xi (C - 1), which is in
   fact lambda gamma (C - 1). Its final value is the honest bound lambda gamma xi C multiplied by gamma xi: the index
   is shifted by one step.

Line 1178 then carries the defect into Eq. (10):

> @combined@

With the t = 1 term kept, the same argument gives

    ||M||_inf <= gamma C + 2 lambda gamma xi C = gamma (1 + 2 lambda xi) / (1 - gamma xi)    (eta_corrected),

which is below 1 only when gamma (1 + xi + 2 lambda xi) < 1, a stricter condition than Eq. (8). Bounding each row
directly, sum_b |pi(b|y) - lambda beta(b|y) p(y, b)| <= 1 + lambda xi_bar and E[prod_{i <= t} c_i] <= (lambda xi_bar)^t
with xi_bar = max_y sum_b beta(b|y) p(y, b) <= xi, gives the sharper

    ||M||_inf <= gamma (1 + lambda xi_bar) / (1 - gamma lambda xi_bar)    (eta_exact),

below 1 exactly when gamma (1 + 2 lambda xi_bar) < 1. Neither bound is exceeded by any instance of the search (table
"Repaired bounds", Eq. 8 or not), and eta_exact is attained (the closed form below).

### A closed form

Take any continuing MDP, a deterministic target pi and the coupling proxy. Then p = 0 on pi's action and p = 1 on the
others, C = gamma P Pi^{beta lambda p} is non-negative, and gamma P^pi - C is positive on the columns of pi's actions
and non-positive elsewhere. So no entry of M = sum_t C^t (gamma P^pi - C) cancels, and every row of M has the absolute
sum

    ||M||_inf = gamma (1 + lambda a) / (1 - gamma lambda a),    a = 1 - beta(pi's action | s) (the same at every s),

with xi = 1 whenever a > 0. Eq. (8) with xi = 1 holds for gamma < 1/2 and lambda <= (1 - 2 gamma) / (2 gamma^2),
where eta = (gamma + 2 lambda gamma^2) / (1 - gamma). With a uniform behaviour over two actions (a = 1/2), gamma = 0.05
and lambda = 1: ||M||_inf = 0.075 / 0.975 = @cf_uniform@ > eta = 0.055 / 0.95 = @cf_eta@. To first order in gamma,
||M||_inf = gamma (1 + lambda a) while eta = gamma, so every such pair violates the bound at small enough gamma. In this
case the sum over N_t is lambda a at every state, so Delta_lambda = lambda a gamma C = @cf_delta@, against the claimed
bound lambda gamma^2 / (1 - gamma) = @cf_delta_claim@. With the `complement` behaviour (a = 1) the modulus is
gamma (1 + lambda) / (1 - gamma lambda), above 1 for gamma > 1 / (1 + 2 lambda): at lambda = 1 Eq. (8) holds up to
gamma = (sqrt(3) - 1) / 2 = 0.366, and at gamma = 0.36, ||M||_inf = 0.72 / 0.64 = 1.125 while eta = @cf_eta_036@: the
operator is not a sup-norm contraction there at all. (For a one-state MDP all rows of M are equal, M has rank one and
its spectral radius is gamma (1 - lambda) / (1 - gamma lambda), 0 at lambda = 1: iterating R still converges, but not
for the reason the theorem gives; the searched instances with ||M||_inf >= 1 also keep a spectral radius below 1.)

The state-level p of Eq. (7) also fails at large discounts. p = d(s) is the same for every action, so when the target
gives little mass to an action b that the behaviour takes, pi(b|s) < lambda beta(b|s) d(s) and N_t is non-empty however
small d(s) is. A small xi = max_s d(s) lets Eq. (8) admit gamma up to 1 / (1 + xi), where eta = gamma (1 + gamma xi)
+ O(xi^2). For a deterministic target and the same d at every state, a row of gamma P^pi - C has the absolute sum
gamma (1 + lambda d (1 - 2 beta(pi's action|s))) and ||C||_inf = gamma lambda d, so to first order in d the modulus is
gamma (1 + lambda d (1 - 2 beta(pi's action|s) + gamma)), above eta whenever lambda (1 - 2 beta(pi's action|s) + gamma)
> gamma, e.g. for every lambda > gamma / (1/2 + gamma) under a uniform behaviour over four actions.
"""


def markdown_section(
    result: SearchResult, examples: list[Example], command: str, csv_rows: int, seconds: float, radii: np.ndarray
) -> str:
    """
    The Markdown report of a search (``theorem1.md``): grid, counts, examples with their independent recheck, the
    repaired bounds and the proof analysis.

    :param examples: the rechecked violations (:func:`recheck` of :func:`select_examples`)
    :param command: the command line that produced the report
    :param csv_rows: rows written by :func:`write_csv`
    :param seconds: total runtime
    :param radii: spectral radii of the instances where Eq. (8) holds and ``||M||_inf >= 1``
    """
    table = counts(result)
    lines = _findings_lines(result, table, command, seconds, radii)
    lines += _search_lines(result, table)
    lines += _breakdown_lines(result, csv_rows)
    lines += _example_lines(examples)
    lines += _repaired_lines(table)
    return "\n".join(lines) + "\n"


def _findings_lines(
    result: SearchResult, table: dict[str, dict[str, float]], command: str, seconds: float, radii: np.ndarray
) -> list[str]:
    config = result.config
    total = table["all"]
    violation = result.arrays["violation"]
    per_gamma = violation[:, :, :, config.kinds.index("state")].sum(axis=(0, 1, 2, 4)) if "state" in config.kinds else []
    state_row = table.get("state", {"violations_high": 0.0, "conditions_high": 0.0})
    top_gamma = max((g for g, n in zip(config.gammas, per_gamma, strict=True) if n), default=math.nan)
    lines = [
        *produced_by("Theorem 1 over small random MDPs with stochastic targets", command),
        f"- numpy {np.__version__}, Python {platform.python_version()}, {platform.platform()}; one BLAS thread; "
        f"runtime {seconds:.1f} s (search {result.seconds:.1f} s).",
        "- Code: `sb3_t4/tabular/theorem1.py`; tests: `tests/test_theorem1.py`; per-configuration numbers: "
        "`theorem1_search.csv`.",
        "",
        "## Findings",
        "",
        f"- {int(total['instances'])} instances (MDP, target, behaviour, p, gamma, lambda); Eq. (8) holds in "
        f"{int(total['conditions'])}; **{int(total['violations'])} of those violate ||M||_inf <= eta** "
        f"({100 * total['violations'] / max(total['conditions'], 1):.1f} %), in every kind of p: "
        + ", ".join(f"{name} {int(row['violations'])}" for name, row in table.items() if name != "all")
        + ".",
        f"- Not an artefact of deterministic targets or of behaviours that miss actions, though rarer without them: "
        f"among the pairs where every action has probability >= {SPREAD} under both policies, "
        f"{int(total['violations_full'])} of the {int(total['conditions_full'])} instances where Eq. (8) holds violate "
        "it. With the exact p of Eq. (7) "
        f"(`state`), violations also occur at large discounts: {int(state_row['violations_high'])} of "
        f"{int(state_row['conditions_high'])} instances with gamma >= 0.6 where Eq. (8) holds, up to gamma = "
        f"{top_gamma} (the proxies need xi near 1 to violate, hence gamma < 1/2 in Eq. 8).",
        f"- In {int(total['not_contraction'])} instances where Eq. (8) holds, ||M||_inf >= 1 (largest "
        f"{_fmt(total['max_modulus'])}): there T4 is not a sup-norm contraction at all. Their spectral radii are all "
        f"below 1 (largest {_fmt(float(radii.max()) if radii.size else math.nan)}), so iterating R still converges there.",
        f"- Largest ratio ||M||_inf / eta under Eq. (8): {_fmt(total['max_ratio'])} (the closed form below, gamma = "
        f"{min(config.gammas)}, lambda = 1). Tightest slack eta - ||M||_inf among the instances that satisfy the bound "
        f"with xi > 0: {total['min_slack']:.2g}, in {_describe(result.instance(tightest(result)))}: equality to rounding, "
        "on the boundary of the region where the closed form violates the bound.",
        "- Every example below is confirmed by an independent dense construction of Eq. (6). The step of the proof that "
        "lets the violations through is the bound on Delta_lambda (Appendix E, paper line 1174), which drops the t = 1 "
        "term; with that term restored (`eta_corrected`) no instance of the search exceeds the bound.",
        "",
    ]
    return lines


def _search_lines(result: SearchResult, table: dict[str, dict[str, float]]) -> list[str]:
    config = result.config
    lines = [
        "## The search",
        "",
        f"Random MDPs `random_mdp(S, A, seed, branching)` (continuing, so every state is reachable and d(s) needs no "
        f"restart convention): S in {list(config.n_states)}, A in {list(config.n_actions)}, seeds 0-{config.seeds - 1}, "
        f"next-state support {['dense' if b is None else b for b in config.branchings]} (a support as large as S is "
        f"skipped): {len(result.cases)} MDPs. Targets {', '.join(f'`{t}`' for t in config.targets)}; behaviours "
        f"{', '.join(f'`{b}`' for b in config.behaviours)}, all {len(config.targets) * len(config.behaviours)} pairs. "
        f"`greedy`, `softmax:T` and `eps:e` are built from Q* at gamma = {config.policy_gamma}; `dirichlet:c` rows are "
        "Dirichlet(c) draws (seeded by the MDP and the spec); `mix:w` = w pi + (1 - w) uniform; `complement` = uniform "
        "over the actions other than the target's most likely one. p: `state` = d(s) = TV(P^beta(s, .), P^pi(s, .)), the "
        "exact p of Eq. (7) (a function of the state only; `sb3_t4.tabular.expected_operator` has only the two proxies, "
        "so this module builds that operator itself), `paper` = Eq. (16), `coupling` = 1 - min(1, pi/beta). xi is the "
        "smallest constant Theorem 1 allows: max_s d(s), or the largest proxy over the pairs beta can store. gamma in "
        f"{list(config.gammas)}; lambda in {list(config.lambdas)}. Operator: Eq. (6) untruncated (no cap, no horizon), "
        "R Q = M Q + b with M = (I - C)^{-1} (gamma P^pi - C), C = gamma lambda P Pi^{beta p}; the modulus is "
        "||M||_inf, the exact Lipschitz constant of R in the sup norm. A violation is ||M||_inf > eta + 1e-10 where "
        "Eq. (8) holds.",
        "",
        f"| p | instances | Eq. 8 holds | violations | violations, every action >= {SPREAD} under both policies "
        "(of Eq. 8) | violations at gamma >= 0.6 (of Eq. 8) | Eq. 8 holds and \\|\\|M\\|\\| >= 1 | max \\|\\|M\\|\\| / eta "
        "| max \\|\\|M\\|\\| | min slack without violation (xi > 0) |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for name, row in table.items():
        lines.append(
            f"| {name} | {int(row['instances'])} | {int(row['conditions'])} | {int(row['violations'])} | "
            f"{int(row['violations_full'])} ({int(row['conditions_full'])}) | {int(row['violations_high'])} "
            f"({int(row['conditions_high'])}) | {int(row['not_contraction'])} | {_fmt(row['max_ratio'])} | "
            f"{_fmt(row['max_modulus'])} | {row['min_slack']:.2g} |"
        )
    return lines


def _breakdown_lines(result: SearchResult, csv_rows: int) -> list[str]:
    config = result.config
    violation = result.arrays["violation"]
    lines: list[str] = []
    conditions = result.arrays["conditions"]
    large = conditions & (result.modulus >= 1.0)
    lines += [
        "",
        "By discount (all kinds of p):",
        "",
        "| gamma | Eq. 8 holds | violations | Eq. 8 and \\|\\|M\\|\\| >= 1 | max \\|\\|M\\|\\| / eta under Eq. 8 |",
        "|---|---|---|---|---|",
    ]
    ratio = np.where(conditions, result.modulus / result.arrays["eta"], np.nan)
    for g, gamma in enumerate(config.gammas):
        block = ratio[..., g, :]
        worst = _fmt(float(np.nanmax(block))) if np.isfinite(block).any() else "-"
        lines.append(
            f"| {gamma} | {int(conditions[..., g, :].sum())} | {int(violation[..., g, :].sum())} | "
            f"{int(large[..., g, :].sum())} | {worst} |"
        )
    lines += [
        "",
        "Violations by pair (all sizes, p, gamma and lambda; rows: targets, columns: behaviours):",
        "",
        "| target \\ behaviour | " + " | ".join(f"`{b}`" for b in config.behaviours) + " |",
        "|---|" + "---|" * len(config.behaviours),
    ]
    for t, target in enumerate(config.targets):
        cells = " | ".join(str(int(violation[:, t, b].sum())) for b in range(len(config.behaviours)))
        lines.append(f"| `{target}` | {cells} |")
    lines += [
        "",
        "`mix:0.9` never violates: a behaviour that close to the target keeps pi(b|s) >= lambda beta(b|s) p(s, b), so "
        "N_t is empty and the weights of the proof stay sub-convex.",
        "",
        f"`theorem1_search.csv` has one row per configuration (p, target, behaviour, gamma) in which Eq. (8) holds for "
        f"at least one instance ({csv_rows} rows): `instances` (MDPs x lambdas), `conditions` (Eq. 8 holds), "
        "`violations`, `not_contraction` (Eq. 8 holds and ||M|| >= 1), then the instance with the largest ratio "
        "||M|| / eta under Eq. (8), a violation whenever `violations > 0`: `n_states`, `n_actions`, `seed`, "
        "`branching` (empty = dense), `lambda`, `xi`, `xi_bar` = max_s sum_a beta(a|s) p(s, a), `lambda_max` of Eq. (8), "
        "`eta` (Eq. 10), `modulus` = ||M||_inf, `ratio`, and the repaired bounds `eta_corrected`, `eta_exact`.",
    ]
    return lines


def _example_lines(examples: list[Example]) -> list[str]:
    lines = [
        "",
        "## Examples, rechecked independently",
        "",
        "Per kind of p: the violation in the smallest MDP, the one in the smallest MDP whose two policies are the most "
        "spread (largest smallest action probability), the one at the largest discount, the largest ratio and the "
        "largest modulus (duplicates dropped). Each is rebuilt from its "
        "parameters (`instance_arrays`), and p, xi, eta and ||M||_inf are recomputed by `reference_disagreement`, "
        "`reference_eta` and `reference_modulus`: the matrices D = gamma P^pi - I and C of Eq. (6) built entry by entry "
        "from the arrays and the Neumann series M = I + sum_t C^t D summed until its certified tail (shown in "
        "parentheses) is below 1e-13; no code is shared with the search's batched solves. `rounded`: the same check on "
        "the arrays rounded to 6 significant digits (rows renormalised), as printed below for the examples with at most 8 "
        "pairs, so those can be reproduced from this page alone.",
        "",
        "| p | S | A | seed | branching | target | behaviour | gamma | lambda | xi | lambda_max | eta | \\|\\|M\\|\\| "
        "(search) | \\|\\|M\\|\\| (reference, tail) | eta (reference) | ratio | spectral radius | rounded: \\|\\|M\\|\\| "
        "/ eta |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for ex in examples:
        r = ex.row
        lines.append(
            f"| {r['kind']} | {r['n_states']} | {r['n_actions']} | {r['seed']} | {r['branching'] or 'dense'} | "
            f"`{r['target']}` | `{r['behaviour']}` | {r['gamma']} | {r['lambda']} | {float(r['xi']):.6g} | "
            f"{float(r['lambda_max']):.4g} | {float(r['eta']):.10g} | {float(r['modulus']):.10g} | "
            f"{ex.reference:.10g} ({ex.error:.0e}) | {ex.eta:.10g} | {float(r['ratio']):.4g} | "
            f"{ex.spectral_radius:.4g} | {ex.rounded[0]:.6g} / {ex.rounded[1]:.6g} |"
        )
    shown: set[tuple[str, str, str, int]] = set()
    for ex in examples:
        r = ex.row
        key = (str(r["kind"]), str(r["target"]), str(r["behaviour"]), int(r["seed"]))
        if int(r["n_states"]) * int(r["n_actions"]) > 8 or key in shown:
            continue
        shown.add(key)
        a = ex.arrays
        lines += [
            "",
            f"{_describe(r)}: ||M||_inf = {ex.reference:.6g} > eta = {ex.eta:.6g} (xi = {float(r['xi']):.6g}).",
            "",
            "```",
            "P[s, a, s'] = [" + ", ".join(_matrix(block) for block in a["kernel"]) + "]",
            f"beta[s, a]  = {_matrix(a['behaviour'])}",
            f"pi[s, a]    = {_matrix(a['target'])}",
            f"p[s, a]     = {_matrix(a['p'])}",
            "```",
        ]
    return lines


def _repaired_lines(table: dict[str, dict[str, float]]) -> list[str]:
    lines: list[str] = []
    lines += [
        "",
        "## Repaired bounds",
        "",
        "Over all instances (Eq. 8 or not); both bounds are derived in the next section.",
        "",
        "| p | \\|\\|M\\|\\| > eta_corrected | min eta_corrected - \\|\\|M\\|\\| | \\|\\|M\\|\\| > eta_exact | "
        "min eta_exact - \\|\\|M\\|\\| |",
        "|---|---|---|---|---|",
    ]
    for name, row in table.items():
        lines.append(
            f"| {name} | {int(row['corrected_violations'])} | {row['corrected_min_slack']:.3g} | "
            f"{int(row['exact_violations'])} | {row['exact_min_slack']:.3g} |"
        )
    analysis = _ANALYSIS
    values = {
        "cf_uniform": f"{0.05 * 1.5 / (1 - 0.025):.10g}",
        "cf_eta": f"{reference_eta(0.05, 1.0, 1.0):.10g}",
        "cf_delta": f"{0.5 * 0.05 / (1 - 0.05):.4g}",
        "cf_delta_claim": f"{0.05**2 / (1 - 0.05):.4g}",
        "cf_eta_036": f"{reference_eta(0.36, 1.0, 1.0):.4g}",
        **QUOTES,
    }
    for key, value in values.items():
        analysis = analysis.replace(f"@{key}@", value)
    lines += ["", analysis.rstrip()]
    return lines


def write_outputs(out: Path, config: SearchConfig, command: str) -> tuple[Path, Path, SearchResult, list[Example]]:
    """
    Run the search, recheck its examples with the reference and write ``theorem1_search.csv`` and ``theorem1.md``.

    :raises RuntimeError: if the reference disagrees with the search on an example
    """
    out.mkdir(parents=True, exist_ok=True)
    start = time.perf_counter()
    result = run_search(config, progress=True)
    csv_path = out / "theorem1_search.csv"
    rows = write_csv(result, csv_path)
    examples = [recheck(result, index) for index in select_examples(result)]
    for ex in examples:
        if abs(ex.reference - float(ex.row["modulus"])) > 1e-9 + ex.error or abs(ex.eta - float(ex.row["eta"])) > 1e-12:
            raise RuntimeError(f"the reference disagrees with the search on {ex.row}")
        if ex.reference - ex.error <= ex.eta:
            raise RuntimeError(f"the reference does not confirm the violation {ex.row}")
    radii = _spectral_radii(result, result.arrays["conditions"] & (result.modulus >= 1.0))
    text = markdown_section(result, examples, command, rows, time.perf_counter() - start, radii)
    md_path = out / "theorem1.md"
    md_path.write_text(text)
    return csv_path, md_path, result, examples


def main(argv: list[str] | None = None) -> int:
    """Command line: ``python -m sb3_t4.tabular.theorem1 --out benchmarks/tabular [--seeds N]``."""
    argv = list(sys.argv[1:] if argv is None else argv)
    parser = argparse.ArgumentParser(prog="python -m sb3_t4.tabular.theorem1", description=__doc__.split("\n\n")[0].strip())
    parser.add_argument("--out", type=Path, default=Path("reports/tabular"), help="output folder (default: %(default)s)")
    parser.add_argument("--seeds", type=int, default=SearchConfig.seeds, help="MDP seeds per size (default: %(default)s)")
    args = parser.parse_args(argv)
    if args.seeds < 1:
        parser.error("--seeds must be >= 1")
    try:
        from sb3_t4.tabular.__main__ import limit_blas_threads

        limit_blas_threads(1)
    except ImportError:
        pass
    command = "python -m sb3_t4.tabular.theorem1 " + shlex.join(argv)
    csv_path, md_path, result, _ = write_outputs(args.out, SearchConfig(seeds=args.seeds), command.strip())
    total = counts(result)["all"]
    print(
        f"{int(total['instances'])} instances, Eq. 8 holds in {int(total['conditions'])}, {int(total['violations'])} "
        f"violate ||M|| <= eta; wrote {csv_path} and {md_path}",
        flush=True,
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
