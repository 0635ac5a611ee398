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
from abc import ABC, abstractmethod
from collections.abc import Callable, Iterable, Iterator, Mapping
from typing import ClassVar, NamedTuple, TypeVar

import torch as th

__all__ = [
    "DISAGREEMENTS",
    "OPERATORS",
    "T4",
    "NStep",
    "OneStep",
    "PengQLambda",
    "RegistryView",
    "Retrace",
    "TraceOperator",
    "TraceResult",
    "Traces",
    "check_disagreement",
    "check_lambda",
    "disagreement_probability",
    "discount_horizon",
    "effective_lengths",
    "later_valid",
    "make_operator",
    "nstep_return",
    "nstep_return_from_last",
    "one_step_return",
    "operator_class",
    "operator_options",
    "operator_order",
    "peng_return",
    "register_operator",
    "retrace_traces",
    "t4_traces",
    "trace_return",
    "valid_lengths",
]

#: Every input name an operator may read.
INPUTS = frozenset({"rewards", "terminations", "mask", "next_values", "q_taken", "log_pi", "log_mu"})
#: Disagreement proxies accepted by T4 (docs/operators.md section 4).
DISAGREEMENTS = ("paper", "coupling")


def check_lambda(lambda_: float) -> float:
    """``lambda_`` as a float, or ValueError when it is outside [0, 1]."""
    value = float(lambda_)
    if not 0.0 <= value <= 1.0:
        raise ValueError(f"lambda_ must be in [0, 1], got {lambda_}")
    return value


def check_disagreement(kind: str) -> str:
    """``kind`` itself, or ValueError when it is not one of :data:`DISAGREEMENTS`."""
    if kind not in DISAGREEMENTS:
        raise ValueError(f"Unknown disagreement {kind!r}: expected one of {DISAGREEMENTS}")
    return kind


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
    lengths: th.Tensor,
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

    :param offset: ``[B, K]`` (``None``: 0)
    :param slope: ``[B, K]`` or a scalar
    :return: ``[B]``
    """
    horizon = rewards.shape[1]
    index = th.arange(horizon, device=rewards.device)
    continues = index[None, :] + 1 < lengths[:, None]  # [B, K]: X_i continues into G_{i+1}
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


def nstep_return_from_last(
    rewards: th.Tensor, terminations: th.Tensor, lengths: th.Tensor, last_values: th.Tensor, gamma: float
) -> th.Tensor:
    """
    :func:`nstep_return` given only the bootstrap value of each segment, in closed form:
    ``sum_{i<L} gamma^i a_i r_i + gamma^L a_L V_{L-1}`` with ``a_i = prod_{j<i} (1 - term_j)``.

    For callers that evaluate ``V`` at the last valid step only (the n-step target of the algorithms): no ``[B, K]``
    ``next_values`` is built. Entries at ``i >= L`` are selected away, never multiplied.

    :param lengths: ``[B]`` the valid lengths ``L`` (``valid_lengths(mask)``, at least 1)
    :param last_values: ``[B]`` ``V_{L-1}``, the value at ``s_L``
    :return: ``[B]``
    """
    horizon = rewards.shape[1]
    index = th.arange(horizon, device=rewards.device)
    alive = th.cumprod(1.0 - terminations, dim=1)  # prod_{j<=i} (1 - term_j)
    before = th.cat([th.ones_like(alive[:, :1]), alive[:, :-1]], dim=1)  # a_i = prod_{j<i} (1 - term_j)
    discount = th.pow(gamma, index.to(rewards.dtype))  # gamma^i
    inside = index[None, :] < lengths[:, None]
    discounted = th.where(inside, (discount * before) * rewards, 0.0).sum(dim=1)
    alive_last = alive.gather(1, (lengths - 1)[:, None]).squeeze(1)  # a_L
    return discounted + th.pow(gamma, lengths.to(rewards.dtype)) * alive_last * last_values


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


def trace_return(
    rewards: th.Tensor,
    terminations: th.Tensor,
    mask: th.Tensor,
    next_values: th.Tensor,
    q_taken: th.Tensor,
    traces: th.Tensor,
    gamma: float,
) -> th.Tensor:
    """
    General Retrace return: ``X_i = V_i + c_{i+1} (G_{i+1} - Q_{i+1})``.

    Where ``c_{i+1} == 0`` the correction is not evaluated at all, so ``G_{i+1}``
    and ``Q_{i+1}`` behind a zero trace are never read.

    :param q_taken: ``[B, K]`` ``Qbar(s_j, a_j)`` (column 0 unused)
    :param traces: ``[B, K]`` ``c_j`` (column 0 unused)
    :return: ``[B]``
    """
    # X_i = V_i + c_{i+1} (G_{i+1} - Q_{i+1}) = (V_i - c_{i+1} Q_{i+1}) + c_{i+1} G_{i+1} where c_{i+1} > 0, else V_i
    successor = th.cat([traces[:, 1:], th.zeros_like(traces[:, :1])], dim=1)  # c_{i+1} beside row i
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


def disagreement_probability(log_pi: th.Tensor, log_mu: th.Tensor, mask: th.Tensor, kind: str = "paper") -> th.Tensor:
    """
    Per-step disagreement probability ``p_j`` of T4.

    - ``"paper"`` (Eq. 16): ``clip(1 - min(mu(a_j|s_j), pi(a_j|s_j)), 0, 1)``.
    - ``"coupling"``: ``1 - min(1, pi/mu)``; its expectation under ``mu`` is ``TV(mu, pi)``.

    :return: ``[B, K]`` in ``[0, 1]``, 0 at column 0 and past the valid length
    """
    return _disagreement(log_pi, log_mu, _later_valid(mask), kind)


def _disagreement(log_pi: th.Tensor, log_mu: th.Tensor, later: th.Tensor, kind: str) -> th.Tensor:
    # disagreement_probability given the later-valid mask
    if kind == "paper":
        p = 1.0 - th.exp(th.clamp(th.minimum(log_mu, log_pi), max=0.0))
    else:
        check_disagreement(kind)
        p = 1.0 - th.exp(th.clamp(_log_ratio(log_pi, log_mu), max=0.0))
    return th.where(later, p, 0.0)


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

    :param p: ``[B, K]`` disagreement probabilities
    :param uniform: ``[B, K]`` draws from ``U(0, 1)``
    :return: traces ``[B, K]`` and ``K_hat`` ``[B]`` (int64)
    """
    return _truncate(p, _later_valid(mask), uniform, lambda_, horizon)


def _truncate(
    p: th.Tensor, later: th.Tensor, uniform: th.Tensor, lambda_: float, horizon: float
) -> tuple[th.Tensor, th.Tensor]:
    # t4_traces given the later-valid mask
    disagree = later & (uniform < p)
    # A_j = 0 past L, so the run of leading disagreements A_1, A_2, ... stops by L: T = 1 + its length <= L.
    running = th.cumprod(disagree[:, 1:], dim=1) > 0  # [B, K - 1]: j < T
    if not math.isinf(horizon) and horizon < p.shape[1]:
        running[:, max(int(horizon) - 1, 0) :] = False  # j < H
    k_hat = 1 + running.sum(dim=1)
    traces = th.cat([th.zeros_like(p[:, :1]), running.to(p.dtype) * lambda_], dim=1)
    return traces, k_hat


def effective_lengths(traces: th.Tensor) -> th.Tensor:
    """
    ``1 + the number of leading non-zero traces c_1, c_2, ...`` (docs/operators.md section 5).

    :param traces: ``[B, K]``, already 0 past the valid length
    :return: ``[B]`` int64
    """
    return 1 + th.cumprod((traces[:, 1:] != 0).long(), dim=1).sum(dim=1)


# --------------------------------------------------------------------------------------
# Operators and registry
# --------------------------------------------------------------------------------------


class Traces(NamedTuple):
    """Trace coefficients ``c`` ``[B, K]`` and, for T4, the disagreement probabilities ``p`` ``[B, K]``."""

    coefs: th.Tensor
    disagreement: th.Tensor | None = None


class TraceResult(NamedTuple):
    """What :meth:`TraceOperator.compute` returns; every tensor is detached from any graph."""

    targets: th.Tensor  # [B], or [B, N] when the values carry N quantiles (TraceOperator.complete)
    lengths: th.Tensor  # [B] int64, effective length (docs/operators.md section 5)
    traces: th.Tensor  # [B, K], c_j (0 at column 0 and past the valid length)
    disagreement: th.Tensor | None  # [B, K] T4's p_j, None for the other operators


class TraceOperator(ABC):
    """
    Base class of the multi-step operators.

    A subclass sets ``reads`` (the inputs it uses, a subset of :data:`INPUTS`),
    ``bootstrap_all`` (False when ``next_values`` is read only at the last step of
    the effective length) and implements :meth:`traces` and :meth:`returns`.
    Operators of the Retrace family only need :meth:`traces`; the default
    :meth:`returns` is :func:`trace_return`.

    What the rest of the package needs to know about an operator is declared here too, so that a
    registered operator appears in RL Zoo, its Optuna sampler, the benchmark presets and the reports
    without further edits: ``uses_lambda`` (whether ``lambda_`` changes its targets: the sampler tunes
    it only then), ``label`` (its name in tables and plots) and ``order`` (its rank in reports and
    presets, smaller first; ties by name).

    :param gamma: Discount factor, in [0, 1]
    :param lambda_: Trace decay, in [0, 1]
    """

    name: ClassVar[str] = ""
    reads: ClassVar[frozenset[str]] = INPUTS
    bootstrap_all: ClassVar[bool] = True
    uses_lambda: ClassVar[bool] = True
    label: ClassVar[str] = ""
    order: ClassVar[int] = 100
    #: the most transitions of a segment the operator reads (``None``: all of them); the algorithms sample no more
    max_length: ClassVar[int | None] = None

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
        traces: th.Tensor,
    ) -> th.Tensor:
        """Targets ``[B]`` given the traces from :meth:`traces`."""
        assert q_taken is not None, f"{type(self).__name__} needs q_taken"
        return trace_return(rewards, terminations, mask, next_values, q_taken, traces, self.gamma)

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
        Targets, effective lengths, traces and (T4) disagreement probabilities.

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
        next_values: th.Tensor,
        q_taken: th.Tensor | None = None,
        lengths: th.Tensor | None = None,
    ) -> TraceResult:
        """
        The :class:`TraceResult` of segments whose traces are already drawn (the second half of
        :meth:`compute`, for callers that need the traces first to decide which values to evaluate).

        ``next_values`` and ``q_taken`` may carry a trailing dimension ``N`` (``[B, K, N]``, e.g. the
        quantiles of a distributional critic): each of the ``N`` columns is then a target of its own,
        all sharing the segment's rewards and traces, and ``targets`` is ``[B, N]``.

        :param lengths: ``effective_lengths(traces.coefs)`` when the caller has it already (it is computed otherwise)
        """
        if next_values.dim() == 2:
            targets = self.returns(rewards, terminations, mask, next_values, q_taken, traces.coefs)
        else:
            batch, horizon, n = next_values.shape

            def per_column(x: th.Tensor) -> th.Tensor:  # [B, K] -> [B * N, K]
                return x.repeat_interleave(n, dim=0)

            def columns_first(x: th.Tensor) -> th.Tensor:  # [B, K, N] -> [B * N, K]
                return x.permute(0, 2, 1).reshape(batch * n, horizon)

            flat = self.returns(
                per_column(rewards),
                per_column(terminations),
                per_column(mask),
                columns_first(next_values),
                None if q_taken is None else columns_first(q_taken),
                per_column(traces.coefs),
            )
            targets = flat.reshape(batch, n)
        if lengths is None:
            lengths = effective_lengths(traces.coefs)
        return TraceResult(targets, lengths, traces.coefs, traces.disagreement)

    def targets(
        self, *args: th.Tensor | th.Generator | None, **kwargs: th.Tensor | th.Generator | None
    ) -> tuple[th.Tensor, th.Tensor]:
        """``(targets [B], lengths [B])`` of :meth:`compute`, which takes the same arguments."""
        result = self.compute(*args, **kwargs)  # type: ignore[arg-type]
        return result.targets, result.lengths

    def _require(self, **tensors: th.Tensor | None) -> None:
        missing = [name for name, value in tensors.items() if value is None]
        if missing:
            raise ValueError(f"operator {self.name!r} reads {', '.join(missing)}, which was not given")

    def __repr__(self) -> str:
        return f"{type(self).__name__}(gamma={self.gamma}, lambda_={self.lambda_})"


OPERATORS: dict[str, type[TraceOperator]] = {}
#: Functions called with the name of each operator registered from now on (the RL Zoo glue adds one, so that an
#: operator registered after the zoo integration ran still gets its zoo algorithms).
REGISTRATION_LISTENERS: list[Callable[[str], None]] = []
_OperatorT = TypeVar("_OperatorT", bound=type[TraceOperator])
_V = TypeVar("_V")


class RegistryView(Mapping[str, _V]):
    """
    A read-only mapping rebuilt from the operator registry on every access (``build()`` returns the table), so that
    what is derived from the registered operators (RL Zoo's algorithms, the benchmark presets) follows it.
    """

    def __init__(self, build: Callable[[], dict[str, _V]], name: str) -> None:
        self._build = build
        self._name = name

    def __getitem__(self, key: str) -> _V:
        return self._build()[key]

    def __iter__(self) -> Iterator[str]:
        return iter(self._build())

    def __len__(self) -> int:
        return len(self._build())

    def __repr__(self) -> str:
        return f"{self._name}({sorted(self)})"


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
        OPERATORS[name] = cls
        cls.name = name
        for listener in list(REGISTRATION_LISTENERS):
            listener(name)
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


def operator_order(names: Iterable[str] | None = None) -> list[str]:
    """Registered operator names (or ``names``, all registered) in report order: ``order``, then name."""
    chosen = OPERATORS if names is None else [operator_class(name).name for name in names]
    return sorted(chosen, key=lambda name: (OPERATORS[name].order, name))


def make_operator(
    operator: str | TraceOperator, gamma: float, lambda_: float = 1.0, *, strict: bool = True, **kwargs: object
) -> TraceOperator:
    """
    Build an operator from its registered name (an instance is returned as is,
    after checking that its ``gamma`` matches).

    Keyword arguments that the operator's constructor does not take (such as
    ``disagreement`` for operators other than T4) are an error when ``strict`` and
    not ``None``; with ``strict=False`` they are dropped (an algorithm passes its
    whole trace configuration to whichever operator it was given).

    :param operator: a name from :data:`OPERATORS` or a :class:`TraceOperator`
    :param gamma: discount factor (owned by the algorithm)
    :param lambda_: trace decay
    """
    cls = operator_class(operator)
    if isinstance(operator, TraceOperator):
        if not math.isclose(operator.gamma, float(gamma), rel_tol=0.0, abs_tol=1e-12):
            raise ValueError(f"the operator's gamma ({operator.gamma}) differs from the algorithm's gamma ({gamma})")
        return operator
    accepted = operator_options(cls)
    options = {}
    for key, value in kwargs.items():
        if accepted is None or key in accepted:
            options[key] = value
        elif strict and value is not None:
            raise ValueError(f"operator {operator!r} does not take {key!r}")
    return cls(gamma=gamma, lambda_=lambda_, **options)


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

    def returns(self, rewards, terminations, mask, next_values, q_taken, traces) -> th.Tensor:
        return one_step_return(rewards, terminations, next_values, self.gamma)


@register_operator("nstep")
class NStep(TraceOperator):
    """Uncorrected n-step return over the whole valid segment (trace 1); ``lambda_`` is ignored."""

    reads = frozenset({"rewards", "terminations", "mask", "next_values"})
    bootstrap_all = False
    uses_lambda = False
    label = "nstep"
    order = 10

    def traces(self, mask, log_pi=None, log_mu=None, uniform=None, generator=None) -> Traces:
        return Traces(_later_valid(mask).to(_float_dtype(mask)))

    def returns(self, rewards, terminations, mask, next_values, q_taken, traces) -> th.Tensor:
        return nstep_return(rewards, terminations, mask, next_values, self.gamma)


@register_operator("pql")
class PengQLambda(TraceOperator):
    """Peng's Q(lambda) (Kozuno et al., 2021): trace ``lambda`` at every step, no correction."""

    reads = frozenset({"rewards", "terminations", "mask", "next_values"})
    label = "PQL"
    order = 20

    def traces(self, mask, log_pi=None, log_mu=None, uniform=None, generator=None) -> Traces:
        return Traces(_later_valid(mask).to(_float_dtype(mask)) * self.lambda_)

    def returns(self, rewards, terminations, mask, next_values, q_taken, traces) -> th.Tensor:
        return peng_return(rewards, terminations, mask, next_values, self.gamma, self.lambda_)


@register_operator("retrace")
class Retrace(TraceOperator):
    """Retrace (Munos et al., 2016): ``c_j = lambda * min(1, pi/mu)``."""

    label = "Retrace"
    order = 30

    def traces(self, mask, log_pi=None, log_mu=None, uniform=None, generator=None) -> Traces:
        self._require(log_pi=log_pi, log_mu=log_mu)
        return Traces(retrace_traces(log_pi, log_mu, mask, self.lambda_))  # type: ignore[arg-type]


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

    def __init__(self, gamma: float, lambda_: float = 1.0, disagreement: str = "paper") -> None:
        super().__init__(gamma, lambda_)
        self.disagreement = check_disagreement(disagreement)
        self.horizon = discount_horizon(self.gamma)

    def traces(self, mask, log_pi=None, log_mu=None, uniform=None, generator=None) -> Traces:
        self._require(log_pi=log_pi, log_mu=log_mu)
        later = _later_valid(mask)
        p = _disagreement(log_pi, log_mu, later, self.disagreement)  # type: ignore[arg-type]
        if uniform is None:
            uniform = th.rand(p.shape, generator=generator, device=p.device, dtype=p.dtype)
        elif uniform.shape != p.shape:
            raise ValueError(f"uniform has shape {tuple(uniform.shape)}, expected {tuple(p.shape)}")
        coefs, _ = _truncate(p, later, uniform, self.lambda_, self.horizon)
        return Traces(coefs, p)

    def __repr__(self) -> str:
        return f"T4(gamma={self.gamma}, lambda_={self.lambda_}, disagreement={self.disagreement!r})"
