"""
The one indexing dialect of the targets, and the batch a target is computed on: the entries of a ``[B, K]`` batch
of segments as flat row indices ``b * K + i`` (row-major), gathered from ``[B, K, *extra]`` tensors into
``[n, *extra]`` and put back.

A target evaluates its networks on a list of such rows, never on a ``[B, K]`` grid: the *valid* rows (``i < L``),
the *bootstrap* rows ``i`` whose ``V(s_{i+1})`` the operator reads, and the *step* rows ``j`` whose
``Qbar(s_j, a_j)`` it reads (docs/operators.md, sections 2 and 5). :class:`SegmentRows` and :func:`plan_rows` make
those lists; the backbones evaluate on them.
"""

from __future__ import annotations

import dataclasses
from typing import Any, NamedTuple

import torch as th

from sb3_t4.buffers import DictObs, Observations, SequenceSamples
from sb3_t4.operators import TraceOperator, Traces, effective_lengths

__all__ = [
    "SegmentRows",
    "TargetBatch",
    "TargetPlan",
    "TargetPolicy",
    "flat_rows",
    "plan_rows",
    "put_rows",
    "put_successors",
    "take_rows",
]


def flat_rows(rows: th.Tensor) -> th.Tensor:
    """The ``True`` entries of a ``[B, K]`` bool tensor as flat indices ``b * K + i`` ``[n]``, in row-major order."""
    return rows.reshape(-1).nonzero().squeeze(1)


def take_rows(x: Observations, index: th.Tensor) -> Observations:
    """The entries ``index`` (flat, :func:`flat_rows`) of a ``[B, K, *extra]`` tensor (or dict of them): ``[n, *extra]``."""
    if isinstance(x, DictObs):
        return DictObs({key: take_rows(value, index) for key, value in x.items()})
    flat = x.reshape(-1, *x.shape[2:])
    if index.numel() == flat.shape[0]:  # every row (the indices of flat_rows are sorted and distinct)
        return flat
    return flat.index_select(0, index)


def put_rows(shape: tuple[int, int], index: th.Tensor, values: th.Tensor) -> th.Tensor:
    """``[B, K, *extra]`` holding ``values`` (``[n, *extra]``) at the flat indices ``index`` and NaN elsewhere."""
    batch, k = shape
    if index.numel() == batch * k:  # every row, in order
        return values.reshape(batch, k, *values.shape[1:])
    out = th.full((batch * k, *values.shape[1:]), float("nan"), dtype=values.dtype, device=values.device)
    out.index_copy_(0, index, values)
    return out.reshape(batch, k, *values.shape[1:])


def put_successors(shape: tuple[int, int], index: th.Tensor, values: th.Tensor) -> th.Tensor:
    """
    ``values`` of the rows ``i`` at ``index`` (``b * K + i``), values about ``s_{i+1}``, placed at step ``j = i + 1`` of
    a ``[B, K, *extra]`` tensor, NaN elsewhere (column 0, and a row ``K - 1``, which has no step to go to).
    """
    batch, k = shape
    out = th.full((batch * (k + 1), *values.shape[1:]), float("nan"), dtype=values.dtype, device=values.device)
    out.index_copy_(0, index + index // k + 1, values)  # row b, column i + 1 of a [B, K + 1] layout
    return out.reshape(batch, k + 1, *values.shape[1:])[:, :k]


class SegmentRows:
    """
    The valid rows of a batch of segments and the lookups between them.

    :param mask: ``[B, K]`` bool, a prefix of ``True`` per segment (as the buffer samples it)
    """

    def __init__(self, mask: th.Tensor) -> None:
        self.mask = mask
        self.shape: tuple[int, int] = (mask.shape[0], mask.shape[1])
        #: ``[n_valid]`` the valid rows ``i < L``, flat
        self.valid = flat_rows(mask)
        self._positions: th.Tensor | None = None

    def position(self, index: th.Tensor) -> th.Tensor:
        """Where the valid flat rows ``index`` sit in :attr:`valid` (to read values computed on the valid rows)."""
        if self._positions is None:
            self._positions = self.mask.reshape(-1).cumsum(0) - 1
        return self._positions[index]

    def successors(self, x: th.Tensor) -> th.Tensor:
        """``x[b, i + 1]`` beside each valid row ``i`` (``a_{i+1}`` beside ``s_{i+1}``), ``[n_valid, *extra]``."""
        return take_rows(x, (self.valid + 1).clamp(max=self.mask.numel() - 1))  # (row K - 1: dropped by to_steps)

    def to_steps(self, values: th.Tensor) -> th.Tensor:
        """Values about ``s_{i+1}`` on the valid rows, ``[n_valid, *extra]``, as a step-indexed ``[B, K, *extra]``."""
        return put_successors(self.shape, self.valid, values)


class TargetPolicy(NamedTuple):
    """The target policy at ``s_{i+1}`` of the valid rows (a backbone's ``_target_policy``)."""

    log_pi: th.Tensor  # [n_valid] log pi(a_{i+1} | s_{i+1})
    state: Any  # what the backbone computed on the way (a distribution, the target actor's means, Q-values)


@dataclasses.dataclass
class TargetBatch:
    """A batch of segments on its way to its targets: what a backbone's evaluations read."""

    data: SequenceSamples  # [B, K] segments from the buffer
    rows: SegmentRows
    ent_coef: th.Tensor | None = None  # SAC's entropy coefficient
    policy: TargetPolicy | None = None  # the target policy on the valid rows, once evaluated


class TargetPlan(NamedTuple):
    """The rows an operator reads, once its traces are drawn."""

    traces: Traces
    lengths: th.Tensor  # [B] int64, the effective lengths E
    v_index: th.Tensor  # [n_v] the bootstrap rows i (V(s_{i+1}) is read), flat
    q_index: th.Tensor | None  # [n_q] the steps j (Qbar(s_j, a_j) is read), flat; None when q_taken is not read


def plan_rows(operator: TraceOperator, traces: Traces) -> TargetPlan:
    """
    Which values ``operator`` reads given its traces: ``V`` at ``i < E`` (at ``i = E - 1`` only when it bootstraps at
    the last step only) and ``q_taken`` at ``1 <= j < E``, ``E`` the effective length.
    """
    coefs = traces.coefs
    batch, k = coefs.shape
    reads_q = "q_taken" in operator.reads
    if k == 1:  # one-transition segments (one_step): E = 1, one bootstrap row, no step row
        lengths = th.ones(batch, dtype=th.long, device=coefs.device)
        no_rows = th.zeros(0, dtype=th.long, device=coefs.device)
        return TargetPlan(traces, lengths, th.arange(batch, device=coefs.device), no_rows if reads_q else None)
    lengths = effective_lengths(coefs)  # [B]
    index = th.arange(k, device=coefs.device)[None, :]  # [1, K]
    if operator.bootstrap_all:
        v_index = flat_rows(index < lengths[:, None])
    else:
        v_index = th.arange(batch, device=coefs.device) * k + (lengths - 1)
    q_index = flat_rows((index >= 1) & (index < lengths[:, None])) if reads_q else None
    return TargetPlan(traces, lengths, v_index, q_index)
