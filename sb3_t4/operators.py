"""
Multi-step trace operators: one-step, uncorrected n-step, Peng's Q(lambda), Retrace and T4.

Every operator maps a batch of segments (tensors of shape ``[B, K]``, as laid
out in the operators contract, ``docs/operators.md``) to one target per segment. The
recursion, written backwards from the last valid transition ``L - 1``, is

    G_i = r_i + gamma * (1 - term_i) * X_i,   target = G_0

with ``X_i = V_i`` at the last valid step and otherwise

    nstep:           X_i = G_{i+1}
    pql:             X_i = (1 - lambda) V_i + lambda G_{i+1}
    retrace / t4:    X_i = V_i + c_{i+1} (G_{i+1} - Q_{i+1})

The functions below are pure tensor functions; the classes bind them to a
discount factor, a lambda and (for T4) a disagreement proxy, declare which
inputs they read, and register themselves by name so that the algorithms and
RL Zoo can build them from a string.
"""

from __future__ import annotations

import inspect
import math
import warnings
from abc import ABC, abstractmethod
from collections.abc import Callable, Iterable, Mapping, Sequence
from typing import Any, ClassVar, NamedTuple, TypeVar

import torch as th

from sb3_t4.deprecation import renamed_keywords
from sb3_t4.registry import Registry

__all__ = [
    "DISAGREEMENTS",
    "OPERATORS",
    "T4",
    "TRACE_ARGUMENTS",
    "NStep",
    "OneStep",
    "PengQLambda",
    "Retrace",
    "TraceOperator",
    "TraceResult",
    "Traces",
    "check_disagreement",
    "check_lambda",
    "check_options",
    "disagreement_probability",
    "discount_horizon",
    "effective_lengths",
    "later_valid",
    "make_operator",
    "nstep_return",
    "nstep_return_from_last",
    "one_step_return",
    "operator_class",
    "operator_defaults",
    "operator_options",
    "operator_order",
    "peng_return",
    "register_operator",
    "retrace_traces",
    "t4_traces",
    "trace_return",
    "valid_lengths",
]

#: The trace arguments every multi-step algorithm adds to its SB3 backbone's, ``(name, default, annotation)``: the
#: operator, ``K``, ``lambda``, the operator's own options and ``C``, the chunk length of sequence sampling (their keys
#: in RL Zoo's YAML and Optuna too).
TRACE_ARGUMENTS = (
    ("operator", "t4", "str | TraceOperator"),
    ("cap_length", 5, "int"),
    ("lambda_", 0.7, "float"),
    ("operator_kwargs", None, "dict[str, Any] | None"),
    ("chunk_length", 1, "int"),
)

#: Every input name an operator may read.
INPUTS = frozenset({"rewards", "terminations", "mask", "next_values", "q_taken", "log_pi", "log_mu"})
#: The disagreement proxies, the values of T4's option ``disagreement``: how ``p_j`` is computed (docs/operators.md
#: section 4).
DISAGREEMENTS = ("paper", "coupling")


def check_lambda(lambda_: float) -> float:
    """``lambda_`` as a float, or ValueError when it is outside [0, 1]."""
    value = float(lambda_)
    if not 0.0 <= value <= 1.0:
        raise ValueError(f"lambda_ must be in [0, 1], got {lambda_}")
    return value


@renamed_keywords("0.4.0", kind="disagreement")
def check_disagreement(disagreement: str) -> str:
    """The proxy ``disagreement`` itself, or ValueError when it is not one of :data:`DISAGREEMENTS`."""
    if disagreement not in DISAGREEMENTS:
        raise ValueError(f"Unknown disagreement {disagreement!r}: expected one of {DISAGREEMENTS}")
    return disagreement


# --------------------------------------------------------------------------------------
# Pure functions
# --------------------------------------------------------------------------------------


def valid_lengths(mask: th.Tensor) -> th.Tensor:
    """
    Number of leading ones of ``mask`` (the valid length ``L`` of each segment).

    :param mask: ``[B, K]``, 1 where the transition belongs to the segment
    :return: ``[B]`` int64
    """
    return th.cumprod((mask > 0).long(), dim=1).sum(dim=1)


def _backward(
    rewards: th.Tensor,
    terminations: th.Tensor,
    valid_lengths: th.Tensor,
    gamma: float,
    next_values: th.Tensor,
    offset: th.Tensor | None,
    slope: th.Tensor | float,
) -> th.Tensor:
    """
    The backward recursion ``G_i = r_i + gamma * (1 - term_i) * X_i`` shared by every built-in operator, with
    ``X_i = V_i`` at the last valid step (``i + 1 >= L``) and ``X_i = offset_i + slope_i * G_{i+1}`` before it,
    evaluated in closed form: ``G_0 = sum_i w_i a_i`` with ``a_i = r_i + gamma (1 - term_i) x_i``,
    ``x_i`` = ``V_i`` at the last step and ``offset_i`` before it, and ``w_i`` the product of the
    ``b_j = gamma (1 - term_j) slope_j`` (0 at the last step) for ``j < i``.

    Entries with zero weight are selected away with ``torch.where``, never multiplied, so NaN in the
    rows an operator does not read (past the valid length, behind a zero trace or a termination)
    cannot leak into the target.

    :param valid_lengths: ``[B]`` ``L`` (:func:`valid_lengths` of the mask)
    :param offset: ``[B, K]`` (``None``: 0)
    :param slope: ``[B, K]`` or a scalar
    :return: ``[B]``
    """
    k = rewards.shape[1]
    index = th.arange(k, device=rewards.device)
    continues = index[None, :] + 1 < valid_lengths[:, None]  # [B, K]: X_i continues into G_{i+1}
    terminal = terminations > 0
    if offset is None:
        offset = th.zeros_like(next_values)
    if not isinstance(slope, th.Tensor):
        slope = th.full_like(rewards, slope)
    x = th.where(continues, offset, next_values)
    a = rewards + gamma * th.where(terminal, 0.0, x)
    step = th.where(continues & ~terminal, gamma * slope, 0.0)  # b_i, as a [B, K] tensor
    weights = th.cumprod(th.cat([th.ones_like(step[:, :1]), step[:, :-1]], dim=1), dim=1)
    return th.where(weights != 0, weights * a, 0.0).sum(dim=1)


def one_step_return(rewards: th.Tensor, terminations: th.Tensor, next_values: th.Tensor, gamma: float) -> th.Tensor:
    """
    One-step TD target ``r_0 + gamma * (1 - term_0) * V_0``.

    :param rewards: ``[B, K]`` (only column 0 is read)
    :param terminations: ``[B, K]`` (only column 0 is read)
    :param next_values: ``[B, K]`` (only column 0 is read)
    :return: ``[B]``
    """
    return rewards[:, 0] + gamma * th.where(terminations[:, 0] > 0, 0.0, next_values[:, 0])


def nstep_return(
    rewards: th.Tensor, terminations: th.Tensor, mask: th.Tensor, next_values: th.Tensor, gamma: float
) -> th.Tensor:
    """
    Uncorrected n-step return ``sum_{i<L} gamma^i r_i + gamma^L (1 - term_{L-1}) V_{L-1}``.

    ``next_values`` is read only at the last valid step ``L - 1``.

    :return: ``[B]``
    """
    return _backward(rewards, terminations, valid_lengths(mask), gamma, next_values, None, 1.0)


@renamed_keywords("0.4.0", lengths="valid_lengths")
def nstep_return_from_last(
    rewards: th.Tensor, terminations: th.Tensor, valid_lengths: th.Tensor, last_values: th.Tensor, gamma: float
) -> th.Tensor:
    """
    :func:`nstep_return` given only the bootstrap value of each segment, in closed form:
    ``sum_{i<L} gamma^i a_i r_i + gamma^L a_L V_{L-1}`` with ``a_i = prod_{j<i} (1 - term_j)``.

    For callers that evaluate ``V`` at the last valid step only (the n-step target of the algorithms): no ``[B, K]``
    ``next_values`` is built. Entries at ``i >= L`` are selected away, never multiplied.

    :param valid_lengths: ``[B]`` ``L`` (:func:`valid_lengths` of the mask, at least 1)
    :param last_values: ``[B]`` ``V_{L-1}``, the value at ``s_L``
    :return: ``[B]``
    """
    k = rewards.shape[1]
    index = th.arange(k, device=rewards.device)
    alive = th.cumprod(1.0 - terminations, dim=1)  # prod_{j<=i} (1 - term_j)
    before = th.cat([th.ones_like(alive[:, :1]), alive[:, :-1]], dim=1)  # a_i = prod_{j<i} (1 - term_j)
    discount = th.pow(gamma, index.to(rewards.dtype))  # gamma^i
    inside = index[None, :] < valid_lengths[:, None]
    discounted = th.where(inside, (discount * before) * rewards, 0.0).sum(dim=1)
    alive_last = alive.gather(1, (valid_lengths - 1)[:, None]).squeeze(1)  # a_L
    return discounted + th.pow(gamma, valid_lengths.to(rewards.dtype)) * alive_last * last_values


def peng_return(
    rewards: th.Tensor,
    terminations: th.Tensor,
    mask: th.Tensor,
    next_values: th.Tensor,
    gamma: float,
    lambda_: float,
) -> th.Tensor:
    """
    Peng's Q(lambda): ``X_i = (1 - lambda) V_i + lambda G_{i+1}``, bootstrapped with ``V_{L-1}``.

    :return: ``[B]``
    """
    # (with lambda = 0, X_i = V_i and G_{i+1} gets weight 0: it is selected away, never multiplied)
    offset = next_values if lambda_ == 0.0 else (1.0 - lambda_) * next_values
    return _backward(rewards, terminations, valid_lengths(mask), gamma, next_values, offset, lambda_)


@renamed_keywords("0.4.0", traces="coefs")
def trace_return(
    rewards: th.Tensor,
    terminations: th.Tensor,
    mask: th.Tensor,
    next_values: th.Tensor,
    q_taken: th.Tensor,
    coefs: th.Tensor,
    gamma: float,
) -> th.Tensor:
    """
    General Retrace return: ``X_i = V_i + c_{i+1} (G_{i+1} - Q_{i+1})``.

    Where ``c_{i+1} == 0`` the correction is not evaluated at all, so ``G_{i+1}``
    and ``Q_{i+1}`` behind a zero trace are never read.

    :param q_taken: ``[B, K]`` ``Qbar(s_j, a_j)`` (column 0 unused)
    :param coefs: ``[B, K]`` ``c_j`` (column 0 unused)
    :return: ``[B]``
    """
    # X_i = V_i + c_{i+1} (G_{i+1} - Q_{i+1}) = (V_i - c_{i+1} Q_{i+1}) + c_{i+1} G_{i+1} where c_{i+1} > 0, else V_i
    successor = th.cat([coefs[:, 1:], th.zeros_like(coefs[:, :1])], dim=1)  # c_{i+1} beside row i
    corrected = successor > 0
    q_next = th.cat([q_taken[:, 1:], th.zeros_like(q_taken[:, :1])], dim=1)
    offset = th.where(corrected, next_values - successor * q_next, next_values)
    slope = th.where(corrected, successor, 0.0)
    return _backward(rewards, terminations, valid_lengths(mask), gamma, next_values, offset, slope)


def _log_ratio(log_pi: th.Tensor, log_mu: th.Tensor) -> th.Tensor:
    # Equal values (the same infinity included) give a ratio of exactly 1.
    return th.where(log_pi == log_mu, th.zeros_like(log_pi), log_pi - log_mu)


def _later_valid(mask: th.Tensor) -> th.Tensor:
    """``[B, K]`` bool: valid entries with index ``j >= 1`` (where traces live)."""
    later = th.cumprod(mask > 0, dim=1) > 0  # the leading ones of the mask
    later[:, 0] = False
    return later


def retrace_traces(log_pi: th.Tensor, log_mu: th.Tensor, mask: th.Tensor, lambda_: float) -> th.Tensor:
    """
    Retrace traces ``c_j = lambda * min(1, pi(a_j|s_j) / mu(a_j|s_j))``, computed in log space.

    :return: ``[B, K]``, 0 at column 0 and past the valid length
    """
    ratio = th.exp(th.clamp(_log_ratio(log_pi, log_mu), max=0.0))
    return th.where(_later_valid(mask), lambda_ * ratio, 0.0)


@renamed_keywords("0.4.0", kind="disagreement")
def disagreement_probability(log_pi: th.Tensor, log_mu: th.Tensor, mask: th.Tensor, disagreement: str = "paper") -> th.Tensor:
    """
    Per-step disagreement probability ``p_j`` of T4, by the proxy ``disagreement`` (T4's option):

    - ``"paper"`` (Eq. 16): ``clip(1 - min(mu(a_j|s_j), pi(a_j|s_j)), 0, 1)``.
    - ``"coupling"``: ``1 - min(1, pi/mu)``; its expectation under ``mu`` is ``TV(mu, pi)``.

    :return: ``[B, K]`` in ``[0, 1]``, 0 at column 0 and past the valid length
    """
    if disagreement == "paper":
        p = 1.0 - th.exp(th.clamp(th.minimum(log_mu, log_pi), max=0.0))
    else:
        check_disagreement(disagreement)
        p = 1.0 - th.exp(th.clamp(_log_ratio(log_pi, log_mu), max=0.0))
    return th.where(_later_valid(mask), p, 0.0)


def discount_horizon(gamma: float) -> float:
    """``H = ceil(1 / (1 - gamma))`` (1e-9 below to absorb rounding), infinite for ``gamma == 1``."""
    if gamma >= 1.0:
        return math.inf
    return float(math.ceil(1.0 / (1.0 - gamma) - 1e-9))


def t4_traces(
    p: th.Tensor, mask: th.Tensor, uniform: th.Tensor, lambda_: float, horizon: float
) -> tuple[th.Tensor, th.Tensor]:
    """
    T4's stochastic truncation.

    ``A_j = 1[u_j < p_j]`` (the chains still disagree: the trace continues), ``T`` the
    first ``j >= 1`` with ``A_j = 0`` (``L`` if none), ``K_hat = max(1, min(H, T, L))``
    and ``c_j = lambda`` for ``1 <= j < K_hat``, 0 from ``K_hat`` on.

    :param p: ``[B, K]`` disagreement probabilities (0 at column 0 and past the valid length, as
        :func:`disagreement_probability` returns them)
    :param uniform: ``[B, K]`` draws from ``U(0, 1)``
    :param horizon: ``H`` (:func:`discount_horizon`)
    :return: the coefficients ``c_j`` ``[B, K]`` and ``K_hat`` ``[B]`` (int64)
    """
    disagree = _later_valid(mask) & (uniform < p)
    # A_j = 0 past L, so the run of leading disagreements A_1, A_2, ... stops by L: T = 1 + its length <= L.
    running = th.cumprod(disagree[:, 1:], dim=1) > 0  # [B, K - 1]: j < T
    if not math.isinf(horizon) and horizon < p.shape[1]:
        running[:, max(int(horizon) - 1, 0) :] = False  # j < H
    k_hat = 1 + running.sum(dim=1)
    coefs = th.cat([th.zeros_like(p[:, :1]), running.to(p.dtype) * lambda_], dim=1)
    return coefs, k_hat


@renamed_keywords("0.4.0", traces="coefs")
def effective_lengths(coefs: th.Tensor) -> th.Tensor:
    """
    ``E = 1 + the number of leading non-zero coefficients c_1, c_2, ...`` (docs/operators.md section 5).

    :param coefs: ``[B, K]`` ``c_j``, already 0 past the valid length
    :return: ``[B]`` int64
    """
    return 1 + th.cumprod((coefs[:, 1:] != 0).long(), dim=1).sum(dim=1)


# --------------------------------------------------------------------------------------
# Operators and registry
# --------------------------------------------------------------------------------------


def _warn_disagreement_renamed(old: str, new: str) -> None:
    warnings.warn(
        f"{old} (the tensor p) is deprecated and will be removed in sb3_t4 0.4.0; use {new} (T4's option "
        "disagreement, the proxy's name, keeps its name)",
        DeprecationWarning,
        stacklevel=3,
    )


class _TraceFields(NamedTuple):
    coefs: th.Tensor
    disagreement_probs: th.Tensor | None = None


class Traces(_TraceFields):
    """
    Trace coefficients ``c`` ``[B, K]`` (``coefs``) and, for T4, the disagreement probabilities ``p`` ``[B, K]``
    (``disagreement_probs``, ``None`` for the other operators). ``disagreement=``, the keyword of ``p`` until
    sb3_t4 0.3.0, still works, with a ``DeprecationWarning``.
    """

    __slots__ = ()

    def __new__(
        cls, coefs: th.Tensor, disagreement_probs: th.Tensor | None = None, *, disagreement: th.Tensor | None = None
    ) -> Traces:
        if disagreement is not None:
            if disagreement_probs is not None:
                raise TypeError("Traces() got both disagreement= and disagreement_probs= (the new name of disagreement=)")
            _warn_disagreement_renamed("Traces(disagreement=...)", "Traces(disagreement_probs=...)")
            disagreement_probs = disagreement
        return super().__new__(cls, coefs, disagreement_probs)

    @property
    def disagreement(self) -> th.Tensor | None:
        """``p`` under its name until sb3_t4 0.3.0 (deprecated: ``disagreement_probs``)."""
        _warn_disagreement_renamed("Traces.disagreement", "Traces.disagreement_probs")
        return self.disagreement_probs


class TraceResult(NamedTuple):
    """What :meth:`TraceOperator.compute` returns; every tensor is detached from any graph."""

    targets: th.Tensor  # [B], or [B, N] when the values carry N quantiles (TraceOperator.complete)
    lengths: th.Tensor  # [B] int64, E, the effective length (docs/operators.md section 5)
    coefs: th.Tensor  # [B, K], c_j (0 at column 0 and past the valid length), as Traces.coefs
    disagreement_probs: th.Tensor | None  # [B, K] T4's p_j, as Traces.disagreement_probs; None for the other operators

    @property
    def traces(self) -> th.Tensor:
        """The trace coefficients under their 0.1.0 name (deprecated: :attr:`coefs`)."""
        warnings.warn("TraceResult.traces is deprecated; use TraceResult.coefs", DeprecationWarning, stacklevel=2)
        return self.coefs

    @property
    def disagreement(self) -> th.Tensor | None:
        """``p`` under its name until sb3_t4 0.3.0 (deprecated: :attr:`disagreement_probs`)."""
        _warn_disagreement_renamed("TraceResult.disagreement", "TraceResult.disagreement_probs")
        return self.disagreement_probs


class TraceOperator(ABC):
    """
    Base class of the multi-step operators.

    An operator is written as two methods, and nothing else of it runs in training:

    - :meth:`traces` (abstract): the trace coefficients ``c_j`` of each segment, from the mask and the policy
      densities it reads;
    - :meth:`returns`: the targets given the traces; the default is the Retrace recursion :func:`trace_return`, so
      operators of the Retrace family only write :meth:`traces`.

    :meth:`compute` (traces, then the returns) and :meth:`complete` (the returns of traces already drawn) are the one
    path that both the algorithms and direct callers take; a subclass may not override them.

    The class attributes declare what the rest of the package needs to know, so that a registered operator works
    in the algorithms, RL Zoo, its Optuna sampler, the benchmark presets and the reports without further edits:

    - ``reads``: the inputs it uses (a subset of :data:`INPUTS`); the algorithms compute no other;
    - ``bootstrap_all``: False when ``next_values`` is read at the last step of the effective length only;
    - ``closed_form``: True when the target is a function of the rewards and of ``V`` at the last valid step only;
      the operator then also implements :meth:`returns_from_last`, and the algorithms evaluate one value per segment;
    - ``max_length``: the most transitions of a segment it reads (``None``: all); the algorithms sample no more;
    - ``uses_lambda`` (whether ``lambda_`` changes its targets: the sampler tunes it only then), ``label`` (its name in
      tables and plots) and ``order`` (its rank in reports and presets, smaller first; ties by name);
    - its own options are the keyword arguments of its constructor beyond ``gamma`` and ``lambda_``, each with a
      default (T4's ``disagreement``); the constructor validates them. The algorithms take them as
      ``operator_kwargs``. ``option_choices`` gives, for an option the zoo's Optuna sampler should tune, the values
      it chooses from.

    :param gamma: Discount factor, in [0, 1]
    :param lambda_: Trace decay, in [0, 1]
    """

    name: ClassVar[str] = ""
    reads: ClassVar[frozenset[str]] = INPUTS
    bootstrap_all: ClassVar[bool] = True
    closed_form: ClassVar[bool] = False
    uses_lambda: ClassVar[bool] = True
    label: ClassVar[str] = ""
    order: ClassVar[int] = 100
    max_length: ClassVar[int | None] = None
    option_choices: ClassVar[Mapping[str, Sequence[Any]]] = {}

    #: The methods that make the path training takes, fixed for every operator.
    _FIXED = ("compute", "complete", "targets")

    def __init_subclass__(cls, **kwargs: Any) -> None:
        super().__init_subclass__(**kwargs)
        overridden = [name for name in cls._FIXED if name in cls.__dict__]
        if overridden:
            raise TypeError(
                f"{cls.__name__} overrides {', '.join(overridden)}: the algorithms and direct callers share one path, "
                "traces() then returns(); put the operator's logic in those two methods"
            )
        if "returns" in cls.__dict__ and "returns_from_last" not in cls.__dict__ and "closed_form" not in cls.__dict__:
            cls.closed_form = False  # a subclass that changes the returns but not their closed form uses its returns()
        if cls.closed_form and (cls.bootstrap_all or cls.reads & {"q_taken", "log_pi", "log_mu"}):
            raise TypeError(
                f"{cls.__name__}.closed_form needs bootstrap_all = False and no q_taken, log_pi or log_mu in reads"
            )
        options = operator_options(cls)  # None: the constructor takes any keyword
        unknown = set(cls.option_choices) - (set(cls.option_choices) if options is None else options)
        if unknown:
            raise TypeError(f"{cls.__name__}.option_choices names {sorted(unknown)}, which its constructor does not take")

    def __init__(self, gamma: float, lambda_: float = 1.0) -> None:
        gamma = float(gamma)
        if not 0.0 <= gamma <= 1.0:
            raise ValueError(f"gamma must be in [0, 1], got {gamma}")
        self.gamma = gamma
        self.lambda_ = check_lambda(lambda_)

    @property
    def reads_behaviour(self) -> bool:
        """Whether the operator reads ``log_mu`` (the behaviour policy's log-probabilities)."""
        return "log_mu" in self.reads

    @property
    def reads_target_policy(self) -> bool:
        """Whether the operator reads ``log_pi`` (the target policy's log-probabilities)."""
        return "log_pi" in self.reads

    @abstractmethod
    def traces(
        self,
        mask: th.Tensor,
        log_pi: th.Tensor | None = None,
        log_mu: th.Tensor | None = None,
        uniform: th.Tensor | None = None,
        generator: th.Generator | None = None,
    ) -> Traces:
        """Trace coefficients ``c_j`` ``[B, K]`` (0 at column 0 and past the valid length)."""

    def returns(
        self,
        rewards: th.Tensor,
        terminations: th.Tensor,
        mask: th.Tensor,
        next_values: th.Tensor,
        q_taken: th.Tensor | None,
        coefs: th.Tensor,
    ) -> th.Tensor:
        """Targets ``[B]`` given the trace coefficients ``c`` ``[B, K]`` drawn by :meth:`traces`."""
        (q_taken,) = self._require(q_taken=q_taken)
        return trace_return(rewards, terminations, mask, next_values, q_taken, coefs, self.gamma)

    def returns_from_last(
        self, rewards: th.Tensor, terminations: th.Tensor, lengths: th.Tensor, last_values: th.Tensor
    ) -> th.Tensor:
        """
        Targets ``[B]`` of a ``closed_form`` operator from ``V`` at the last valid step only.

        :param lengths: ``[B]`` effective lengths ``E`` (:func:`effective_lengths` of the traces)
        :param last_values: ``[B]`` ``V_{E-1}``
        """
        raise NotImplementedError(f"{type(self).__name__} is not closed_form")

    @th.no_grad()
    def compute(
        self,
        rewards: th.Tensor,
        terminations: th.Tensor,
        mask: th.Tensor,
        next_values: th.Tensor,
        q_taken: th.Tensor | None = None,
        log_pi: th.Tensor | None = None,
        log_mu: th.Tensor | None = None,
        uniform: th.Tensor | None = None,
        generator: th.Generator | None = None,
    ) -> TraceResult:
        """
        Targets, effective lengths, traces and (T4) disagreement probabilities: :meth:`traces`, then
        :meth:`complete`, as the algorithms call them.

        All inputs are ``[B, K]``; see docs/operators.md section 2 for their meaning.
        Inputs the operator does not read may be ``None`` or hold anything.
        """
        tr = self.traces(mask, log_pi=log_pi, log_mu=log_mu, uniform=uniform, generator=generator)
        return self.complete(tr, rewards, terminations, mask, next_values, q_taken)

    @th.no_grad()
    def complete(
        self,
        traces: Traces,
        rewards: th.Tensor,
        terminations: th.Tensor,
        mask: th.Tensor,
        next_values: th.Tensor | None = None,
        q_taken: th.Tensor | None = None,
        lengths: th.Tensor | None = None,
        last_values: th.Tensor | None = None,
    ) -> TraceResult:
        """
        The :class:`TraceResult` of segments whose traces are already drawn (the second half of
        :meth:`compute`, for callers that need the traces first to decide which values to evaluate).

        ``next_values`` and ``q_taken`` may carry a trailing dimension ``N`` (``[B, K, N]``, e.g. the
        quantiles of a distributional critic): each of the ``N`` columns is then a target of its own,
        all sharing the segment's rewards and traces, and ``targets`` is ``[B, N]``.

        :param lengths: ``effective_lengths(traces.coefs)`` when the caller has it already (it is computed otherwise)
        :param last_values: for a ``closed_form`` operator, instead of ``next_values``: ``V_{E-1}`` alone, ``[B]`` (or
            ``[B, N]``), the one value per segment it reads (what the algorithms evaluate)
        """
        if lengths is None:
            lengths = effective_lengths(traces.coefs)
        if last_values is not None and not self.closed_form:
            raise ValueError(f"operator {self.name!r} is not closed_form: give next_values [B, K], not last_values")
        if self.closed_form:
            if last_values is None:
                (values,) = self._require(next_values=next_values)
                last_values = values[th.arange(rewards.shape[0], device=rewards.device), lengths - 1]
            if last_values.dim() == 1:
                targets = self.returns_from_last(rewards, terminations, lengths, last_values)
            else:  # [B, N]: the N columns as B * N segments, each row repeated, in one call
                n = last_values.shape[1]
                flat = self.returns_from_last(
                    rewards.repeat_interleave(n, dim=0),
                    terminations.repeat_interleave(n, dim=0),
                    lengths.repeat_interleave(n, dim=0),
                    last_values.reshape(-1),
                )
                targets = flat.reshape(-1, n)
        elif next_values is None:
            raise ValueError(f"operator {self.name!r} reads next_values, which was not given")
        elif next_values.dim() == 2:
            targets = self.returns(rewards, terminations, mask, next_values, q_taken, traces.coefs)
        else:
            batch, k, n = next_values.shape

            def per_column(x: th.Tensor) -> th.Tensor:  # [B, K] -> [B * N, K]
                return x.repeat_interleave(n, dim=0)

            def columns_first(x: th.Tensor) -> th.Tensor:  # [B, K, N] -> [B * N, K]
                return x.permute(0, 2, 1).reshape(batch * n, k)

            flat = self.returns(
                per_column(rewards),
                per_column(terminations),
                per_column(mask),
                columns_first(next_values),
                None if q_taken is None else columns_first(q_taken),
                per_column(traces.coefs),
            )
            targets = flat.reshape(batch, n)
        return TraceResult(targets, lengths, traces.coefs, traces.disagreement_probs)

    def targets(self, *args: Any, **kwargs: Any) -> tuple[th.Tensor, th.Tensor]:
        """``(targets [B], lengths [B])`` of :meth:`compute`, which takes the same arguments."""
        result = self.compute(*args, **kwargs)
        return result.targets, result.lengths

    def _require(self, **tensors: th.Tensor | None) -> tuple[th.Tensor, ...]:
        """The given tensors, in order; ValueError naming those that are ``None``."""
        missing = [name for name, value in tensors.items() if value is None]
        if missing:
            raise ValueError(f"operator {self.name!r} reads {', '.join(missing)}, which was not given")
        return tuple(value for value in tensors.values() if value is not None)

    def __repr__(self) -> str:
        """The class with ``gamma``, ``lambda_`` and each option it declares, as its attribute of that name holds it."""
        options = "".join(f", {name}={getattr(self, name)!r}" for name in operator_defaults(type(self)) if hasattr(self, name))
        return f"{type(self).__name__}(gamma={self.gamma}, lambda_={self.lambda_}{options})"


#: Operator name -> class (:func:`register_operator`); :meth:`~sb3_t4.registry.Registry.subscribe` is called back
#: with the name of each operator registered from then on.
OPERATORS: Registry[type[TraceOperator]] = Registry("operator")
_OperatorT = TypeVar("_OperatorT", bound=type[TraceOperator])


def register_operator(name: str, *, overwrite: bool = False) -> Callable[[_OperatorT], _OperatorT]:
    """
    Class decorator: make a :class:`TraceOperator` subclass available by ``name``
    to :func:`make_operator`, the algorithms' ``operator=`` argument and RL Zoo.

    .. code-block:: python

        @register_operator("tree_backup")
        class TreeBackup(TraceOperator):
            reads = frozenset({"rewards", "terminations", "mask", "next_values", "q_taken", "log_pi"})

            def traces(self, mask, log_pi=None, log_mu=None, uniform=None, generator=None):
                coefs = self.lambda_ * th.exp(th.clamp(log_pi, max=0.0))
                return Traces(th.where(later_valid(mask), coefs, 0.0))
    """
    if not isinstance(name, str) or not name:
        raise ValueError(f"operator name must be a non-empty string, got {name!r}")

    def decorator(cls: _OperatorT) -> _OperatorT:
        if not (isinstance(cls, type) and issubclass(cls, TraceOperator)):
            raise TypeError(f"@register_operator({name!r}) expects a TraceOperator subclass, got {cls!r}")
        unknown = set(cls.reads) - INPUTS
        if unknown:
            raise ValueError(f"{cls.__name__}.reads has unknown inputs {sorted(unknown)}; allowed: {sorted(INPUTS)}")
        if name in OPERATORS and OPERATORS[name] is not cls and not overwrite:
            raise ValueError(f"an operator named {name!r} is already registered ({OPERATORS[name].__name__})")
        cls.name = name
        OPERATORS[name] = cls
        return cls

    return decorator


def operator_class(operator: str | TraceOperator) -> type[TraceOperator]:
    """The class behind an operator name or instance (ValueError listing the registered names otherwise)."""
    if isinstance(operator, TraceOperator):
        return type(operator)
    if isinstance(operator, str) and operator in OPERATORS:
        return OPERATORS[operator]
    raise ValueError(f"Unknown operator {operator!r}: expected one of {sorted(OPERATORS)} or a TraceOperator instance")


def operator_options(operator: str | TraceOperator | type[TraceOperator]) -> frozenset[str] | None:
    """
    The constructor arguments of an operator beyond ``gamma`` and ``lambda_`` (``{"disagreement"}`` for
    T4, empty for the others); ``None`` when the constructor takes ``**kwargs`` (any keyword).
    """
    cls = operator if isinstance(operator, type) else operator_class(operator)
    parameters = inspect.signature(cls.__init__).parameters
    if any(p.kind is inspect.Parameter.VAR_KEYWORD for p in parameters.values()):
        return None
    return frozenset(parameters) - {"self", "gamma", "lambda_"}


def operator_defaults(operator: str | TraceOperator | type[TraceOperator]) -> dict[str, Any]:
    """
    The options an operator declares (:func:`operator_options`) with their defaults, in its constructor's order
    (``{"disagreement": "paper"}`` for T4); an option without a default maps to ``inspect.Parameter.empty``, and a
    constructor with ``**kwargs`` declares only its named ones.
    """
    cls = operator if isinstance(operator, type) else operator_class(operator)
    parameters = inspect.signature(cls.__init__).parameters
    named = (inspect.Parameter.POSITIONAL_OR_KEYWORD, inspect.Parameter.KEYWORD_ONLY)
    return {name: p.default for name, p in parameters.items() if p.kind in named and name not in {"self", "gamma", "lambda_"}}


def operator_order(names: Iterable[str] | None = None) -> list[str]:
    """Registered operator names (or ``names``, all registered) in report order: ``order``, then name."""
    chosen = OPERATORS if names is None else [operator_class(name).name for name in names]
    return sorted(chosen, key=lambda name: (OPERATORS[name].order, name))


def check_options(operator: str | TraceOperator, options: Mapping[str, Any] | None) -> dict[str, Any]:
    """
    ``options`` as a dict, or ``ValueError`` when the operator does not take one of them (an operator instance takes
    none: it is configured already); an option set to ``None`` that the operator does not take is dropped. The values
    are the operator constructor's to validate.
    """
    # frozenset(): an instance takes none; None: a constructor with **kwargs takes any
    accepted = frozenset() if isinstance(operator, TraceOperator) else operator_options(operator_class(operator))
    chosen = {key: value for key, value in (options or {}).items() if value is not None or accepted is None or key in accepted}
    if not chosen:
        return chosen
    if not all(isinstance(key, str) for key in chosen):
        raise ValueError(f"operator_kwargs must have string keys, got {sorted(map(repr, chosen))}")
    if isinstance(operator, TraceOperator):
        raise ValueError(
            f"operator_kwargs {sorted(chosen)} given with an operator instance ({operator!r}); configure the instance "
            "itself, or pass the operator by name"
        )
    cls = operator_class(operator)
    unknown = sorted(set(chosen) - accepted) if accepted is not None else []
    if unknown:
        takes = f"its options are {sorted(accepted)}" if accepted else "it has no options"
        raise ValueError(f"operator {cls.name!r} does not take {', '.join(map(repr, unknown))} ({takes})")
    return chosen


def make_operator(operator: str | TraceOperator, gamma: float, lambda_: float = 1.0, **options: Any) -> TraceOperator:
    """
    Build an operator from its registered name and its own options (an instance is returned as is, after checking
    that its ``gamma`` matches; it takes no options).

    :param operator: a name from :data:`OPERATORS` or a :class:`TraceOperator`
    :param gamma: discount factor (owned by the algorithm)
    :param lambda_: trace decay
    :param options: the operator's own options (T4: ``disagreement``); one it does not take is a ``ValueError``
    """
    options = check_options(operator, options)
    if isinstance(operator, TraceOperator):
        if not math.isclose(operator.gamma, float(gamma), rel_tol=0.0, abs_tol=1e-12):
            raise ValueError(f"the operator's gamma ({operator.gamma}) differs from the algorithm's gamma ({gamma})")
        return operator
    return operator_class(operator)(gamma=gamma, lambda_=lambda_, **options)


def _float_dtype(mask: th.Tensor) -> th.dtype:
    return mask.dtype if mask.is_floating_point() else th.float32


def later_valid(mask: th.Tensor) -> th.Tensor:
    """Public alias of the ``[B, K]`` mask of valid entries with ``j >= 1`` (for user-defined traces)."""
    return _later_valid(mask)


@register_operator("one_step")
class OneStep(TraceOperator):
    """One-step TD target (SAC's / TD3's own); ``lambda_`` is ignored."""

    reads = frozenset({"rewards", "terminations", "next_values"})
    bootstrap_all = False
    uses_lambda = False
    label = "one-step"
    order = 0
    max_length = 1

    def traces(self, mask, log_pi=None, log_mu=None, uniform=None, generator=None) -> Traces:
        return Traces(th.zeros(mask.shape, dtype=_float_dtype(mask), device=mask.device))

    def returns(self, rewards, terminations, mask, next_values, q_taken, coefs) -> th.Tensor:
        return one_step_return(rewards, terminations, next_values, self.gamma)


@register_operator("nstep")
class NStep(TraceOperator):
    """Uncorrected n-step return over the whole valid segment (trace 1); ``lambda_`` is ignored."""

    reads = frozenset({"rewards", "terminations", "mask", "next_values"})
    bootstrap_all = False
    closed_form = True
    uses_lambda = False
    label = "nstep"
    order = 10

    def traces(self, mask, log_pi=None, log_mu=None, uniform=None, generator=None) -> Traces:
        return Traces(_later_valid(mask).to(_float_dtype(mask)))

    def returns(self, rewards, terminations, mask, next_values, q_taken, coefs) -> th.Tensor:
        return nstep_return(rewards, terminations, mask, next_values, self.gamma)

    def returns_from_last(self, rewards, terminations, lengths, last_values) -> th.Tensor:
        return nstep_return_from_last(rewards, terminations, lengths, last_values, self.gamma)


@register_operator("pql")
class PengQLambda(TraceOperator):
    """Peng's Q(lambda) (Kozuno et al., 2021): trace ``lambda`` at every step, no correction."""

    reads = frozenset({"rewards", "terminations", "mask", "next_values"})
    label = "PQL"
    order = 20

    def traces(self, mask, log_pi=None, log_mu=None, uniform=None, generator=None) -> Traces:
        return Traces(_later_valid(mask).to(_float_dtype(mask)) * self.lambda_)

    def returns(self, rewards, terminations, mask, next_values, q_taken, coefs) -> th.Tensor:
        return peng_return(rewards, terminations, mask, next_values, self.gamma, self.lambda_)


@register_operator("retrace")
class Retrace(TraceOperator):
    """Retrace (Munos et al., 2016): ``c_j = lambda * min(1, pi/mu)``."""

    label = "Retrace"
    order = 30

    def traces(self, mask, log_pi=None, log_mu=None, uniform=None, generator=None) -> Traces:
        log_pi, log_mu = self._require(log_pi=log_pi, log_mu=log_mu)
        return Traces(retrace_traces(log_pi, log_mu, mask, self.lambda_))


@register_operator("t4")
class T4(TraceOperator):
    """
    T4, Time To Truncate Trajectory: Retrace whose traces are ``lambda * A_j`` with
    ``A_j ~ Bernoulli(p_j)``, truncated at the first agreement or at the discount
    horizon ``ceil(1 / (1 - gamma))`` (docs/operators.md section 4).

    :param gamma: Discount factor
    :param lambda_: Trace decay (the paper uses 0.7 on MuJoCo, 1 on Atari)
    :param disagreement: ``"paper"`` (Eq. 16, the default) or ``"coupling"``
        (``1 - min(1, pi/mu)``, an unbiased estimate of the action-level TV distance)
    """

    label = "T4"
    order = 40
    option_choices = {"disagreement": DISAGREEMENTS}

    def __init__(self, gamma: float, lambda_: float = 1.0, disagreement: str = "paper") -> None:
        super().__init__(gamma, lambda_)
        self.disagreement = check_disagreement(disagreement)
        self.horizon = discount_horizon(self.gamma)  # H

    def traces(self, mask, log_pi=None, log_mu=None, uniform=None, generator=None) -> Traces:
        log_pi, log_mu = self._require(log_pi=log_pi, log_mu=log_mu)
        p = disagreement_probability(log_pi, log_mu, mask, self.disagreement)
        if uniform is None:
            uniform = th.rand(p.shape, generator=generator, device=p.device, dtype=p.dtype)
        elif uniform.shape != p.shape:
            raise ValueError(f"uniform has shape {tuple(uniform.shape)}, expected {tuple(p.shape)}")
        coefs, _ = t4_traces(p, mask, uniform, self.lambda_, self.horizon)
        return Traces(coefs, p)
