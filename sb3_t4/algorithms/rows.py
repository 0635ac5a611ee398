"""
The one indexing dialect of the targets, and the batch a target is computed on: the entries of a ``[B, K]`` batch
of segments as flat row indices ``b * K + i`` (row-major), gathered from ``[B, K, *extra]`` tensors into
``[n, *extra]`` and put back.

A target evaluates its networks on a list of such rows, never on a ``[B, K]`` grid: the *valid* rows (``i < L``),
the *bootstrap* rows ``i`` whose ``V(s_{i+1})`` the operator reads, and the *step* rows ``j`` whose
``Qbar(s_j, a_j)`` it reads (docs/operators.md, sections 2 and 5). :class:`SegmentRows` and :func:`plan_rows` make
those lists; the backbones evaluate on them.

Segments sampled in chunks (sequence sampling) share stored steps: there, :class:`SegmentRows` keeps one row per
distinct stored step (its :attr:`~SegmentRows.valid`), and :meth:`SegmentRows.distinct` reduces any list of rows to
one per stored step, so that every network input is evaluated once per stored step and gathered back to each row.

A list of rows is gathered (and scattered back) in its own order. The gather is skipped only where the producer of the
list knows it to be every row of the batch in order (``every_row``: :attr:`SegmentRows.valid_every_row`,
:attr:`TargetPlan.v_every_row`), never because it has ``B * K`` entries: the rows of :meth:`SegmentRows.distinct` follow
the stored steps, and those of :meth:`SegmentRows.successors` are shifted by one.
"""

from __future__ import annotations

from typing import NamedTuple, cast, overload

import torch as th

from sb3_t4.buffers import DictObs, Observations, SequenceSamples
from sb3_t4.operators import TraceOperator, TraceResult, Traces, effective_lengths

__all__ = [
    "RowSet",
    "SegmentRows",
    "TargetPlan",
    "flat_rows",
    "plan_rows",
    "put_rows",
    "put_successors",
    "take_rows",
]


def flat_rows(rows: th.Tensor) -> th.Tensor:
    """The ``True`` entries of a ``[B, K]`` bool tensor as flat indices ``b * K + i`` ``[n]``, in row-major order."""
    return rows.reshape(-1).nonzero().squeeze(1)


@overload
def take_rows(x: th.Tensor, index: th.Tensor, every_row: bool = False) -> th.Tensor: ...
@overload
def take_rows(x: DictObs, index: th.Tensor, every_row: bool = False) -> DictObs: ...
@overload
def take_rows(x: Observations, index: th.Tensor, every_row: bool = False) -> Observations: ...
def take_rows(x: Observations, index: th.Tensor, every_row: bool = False) -> Observations:
    """
    The entries ``index`` (flat, :func:`flat_rows`) of a ``[B, K, *extra]`` tensor (or dict of them), in the order of
    ``index``: ``[n, *extra]``.

    :param every_row: ``True`` only where the producer of ``index`` guarantees that it is exactly ``arange(B * K)``,
        every row in order (:attr:`SegmentRows.valid_every_row`, :attr:`TargetPlan.v_every_row`): the flat tensor is
        then returned without a gather. A count of ``B * K`` entries alone proves nothing (the rows of
        :meth:`SegmentRows.distinct` come in the order of their stored steps, those of :meth:`SegmentRows.successors`
        shifted by one), so without the guarantee ``index`` is always gathered.
    """
    if isinstance(x, DictObs):
        return DictObs({key: take_rows(value, index, every_row) for key, value in x.items()})
    flat = x.reshape(-1, *x.shape[2:])
    if every_row:
        _check_every_row(index, flat.shape[0])
        return flat
    return flat.index_select(0, index)


def put_rows(shape: tuple[int, int], index: th.Tensor, values: th.Tensor, every_row: bool = False) -> th.Tensor:
    """
    ``[B, K, *extra]`` holding ``values`` (``[n, *extra]``, in the order of ``index``) at the flat indices ``index`` and
    NaN elsewhere.

    :param every_row: as for :func:`take_rows`: ``index`` is guaranteed by its producer to be ``arange(B * K)``, and
        ``values`` is reshaped without a scatter
    """
    batch, k = shape
    if every_row:
        _check_every_row(index, batch * k)
        return values.reshape(batch, k, *values.shape[1:])
    out = th.full((batch * k, *values.shape[1:]), float("nan"), dtype=values.dtype, device=values.device)
    out.index_copy_(0, index, values)
    return out.reshape(batch, k, *values.shape[1:])


def _check_every_row(index: th.Tensor, n_rows: int) -> None:
    # The producer's guarantee is about the order, which only a device sync could check; its count is checked here
    if index.numel() != n_rows:
        raise ValueError(f"every_row=True for an index of {index.numel()} entries, but the batch has {n_rows} rows")


def put_successors(shape: tuple[int, int], index: th.Tensor, values: th.Tensor) -> th.Tensor:
    """
    ``values`` of the rows ``i`` at ``index`` (``b * K + i``), values about ``s_{i+1}``, placed at step ``j = i + 1`` of
    a ``[B, K, *extra]`` tensor, NaN elsewhere (column 0, and a row ``K - 1``, which has no step to go to).
    """
    batch, k = shape
    out = th.full((batch * (k + 1), *values.shape[1:]), float("nan"), dtype=values.dtype, device=values.device)
    out.index_copy_(0, index + index // k + 1, values)  # row b, column i + 1 of a [B, K + 1] layout
    return out.reshape(batch, k + 1, *values.shape[1:])[:, :k]


class RowSet(NamedTuple):
    """
    The rows a network is evaluated on for a list of rows (:meth:`SegmentRows.select`): one per stored step where the
    segments share steps (chunks), the list itself otherwise; :meth:`back` puts the values in the list's order.
    """

    flat: th.Tensor  # [n] flat rows b * K + i to evaluate, in evaluation order
    inverse: th.Tensor | None = None  # [len(list)] where each row of the list finds its value; None: flat is the list
    every_row: bool = False  # flat is exactly arange(B * K), every row in order: take() skips its gather

    def take(self, x: Observations) -> th.Tensor:
        """
        The entries of a ``[B, K, *extra]`` tensor at :attr:`flat`: ``[n, *extra]`` (of a dict of them, a
        :class:`~sb3_t4.buffers.DictObs`, which the networks and ``th.cat`` take as they take a tensor).
        """
        return cast(th.Tensor, take_rows(x, self.flat, every_row=self.every_row))

    def back(self, values: th.Tensor) -> th.Tensor:
        """Values computed on :attr:`index` ``[n, *extra]``, in the order of the list the rows were selected for."""
        return values if self.inverse is None else values[self.inverse]


class SegmentRows:
    """
    The valid rows of a batch of segments and the lookups between them.

    Without ``storage_rows`` (segments drawn independently), :attr:`valid` is every valid row. With ``storage_rows`` (segments
    sampled in chunks, whose rows share stored transitions), :attr:`valid` holds one row per distinct stored
    transition among the valid ones: the values a target computes there are a function of the stored transition only
    (``s_i``, ``s_{i+1}``, ``a_i`` and, within the segment, ``a_{i+1}``), and every valid row reads them at its
    stored transition's representative (:meth:`position`, :meth:`to_steps`).

    :param mask: ``[B, K]`` bool, a prefix of ``True`` per segment (as the buffer samples it)
    :param storage_rows: ``[B, K]`` int64, the storage row of each transition (:attr:`SequenceSamples.storage_rows`),
        or ``None``
    """

    def __init__(self, mask: th.Tensor, storage_rows: th.Tensor | None = None) -> None:
        self.mask = mask
        self.shape: tuple[int, int] = (mask.shape[0], mask.shape[1])
        #: ``[B * K]`` the storage row of each flat row, or ``None`` without chunks
        self.storage_rows = None if storage_rows is None else storage_rows.reshape(-1)
        #: ``[n_valid]`` every valid row ``i < L``, flat
        self.all_valid = flat_rows(mask)
        #: ``[n]`` the rows the per-row values are computed on: every valid row (in row order), or one per distinct
        #: stored transition (in the order of the stored transitions, not of the rows)
        self.valid = self.all_valid
        #: whether :attr:`valid` is exactly ``arange(B * K)``, every row in order (no chunks, no segment cut short): the
        #: guarantee :func:`take_rows` needs to skip its gather. ``flat_rows`` is sorted and distinct, so without
        #: chunks a full count is that; with chunks :attr:`valid` follows the stored steps and is always gathered.
        self.valid_every_row = self.storage_rows is None and self.all_valid.numel() == mask.numel()
        self._positions: th.Tensor | None = None
        self._expand: th.Tensor | None = None  # position in valid of each all_valid row, when they differ
        if self.storage_rows is not None:
            batch, k = self.shape
            unique, inverse = th.unique(self.storage_rows[self.all_valid], return_inverse=True)
            # The representative of a stored transition: its row at the smallest column, so that a_{i+1} is read inside
            # the segment wherever some row has it there (a row at column K - 1 has no a_{i+1}; an episode end or the
            # write head after the transition is the same for every row that holds it)
            score = (self.all_valid % k) * (batch * k) + self.all_valid
            best = th.full(unique.shape, batch * k * k, dtype=score.dtype, device=score.device)
            best.scatter_reduce_(0, inverse, score, reduce="amin")
            self.valid = best % (batch * k)
            self._expand = inverse

    def position(self, index: th.Tensor) -> th.Tensor:
        """Where the valid flat rows ``index`` read their values in :attr:`valid`."""
        if self._positions is None:
            if self._expand is None:
                self._positions = self.mask.reshape(-1).cumsum(0) - 1
            else:
                self._positions = th.full((self.mask.numel(),), -1, dtype=th.long, device=self.mask.device)
                self._positions.index_copy_(0, self.all_valid, self._expand)
        return self._positions[index]

    def distinct(self, index: th.Tensor) -> tuple[th.Tensor, th.Tensor | None]:
        """
        ``index`` (valid flat rows) reduced to one row per stored transition, in the order of the stored transitions
        (not of ``index``), and where each of ``index`` finds its own in that list (``values[inverse]`` puts values
        computed on the reduced rows back in the order of ``index``). Without chunks: ``index`` itself and ``None``
        (``inverse`` is ``None`` exactly when the rows are ``index``, in its order).
        """
        if self.storage_rows is None or index.numel() == 0:
            return index, None
        # the stored transitions are those of valid already: mark the ones index reaches (no sort)
        position = self.position(index)
        reached = th.zeros(self.valid.shape, dtype=th.bool, device=index.device)
        reached[position] = True
        rank = reached.cumsum(0) - 1
        return self.valid[reached], rank[position]

    def select(self, index: th.Tensor, every_row: bool = False) -> RowSet:
        """
        The rows to evaluate for the valid flat rows ``index``: :meth:`distinct`'s, as a :class:`RowSet`.

        :param every_row: the producer of ``index`` guarantees that it is ``arange(B * K)`` (:attr:`TargetPlan.v_every_row`);
            kept only where the rows are ``index`` itself, in its order (no chunks)
        """
        reduced, inverse = self.distinct(index)
        return RowSet(reduced, inverse, every_row and inverse is None)

    @property
    def valid_rows(self) -> RowSet:
        """:attr:`valid` as a :class:`RowSet` (one row per stored step with chunks; gather-free when every row is valid)."""
        return RowSet(self.valid, None, self.valid_every_row)

    def successors(self, x: th.Tensor) -> th.Tensor:
        """``x[b, i + 1]`` beside each row ``i`` of :attr:`valid` (``a_{i+1}`` beside ``s_{i+1}``), ``[n, *extra]``."""
        # a shifted index, gathered even when it has B * K entries (row K - 1 reads the next segment: dropped by to_steps)
        return take_rows(x, (self.valid + 1).clamp(max=self.mask.numel() - 1))

    def to_steps(self, values: th.Tensor) -> th.Tensor:
        """Values about ``s_{i+1}`` on :attr:`valid`, ``[n, *extra]``, as a step-indexed ``[B, K, *extra]``."""
        if self._expand is not None:
            values = values[self._expand]
        return put_successors(self.shape, self.all_valid, values)


class TargetPlan(NamedTuple):
    """The rows an operator reads, once its traces are drawn (:func:`plan_rows`), and its returns from their values."""

    traces: Traces
    lengths: th.Tensor  # [B] int64, the effective lengths E
    v_index: th.Tensor  # [n_v] the bootstrap rows i (V(s_{i+1}) is read), flat
    q_index: th.Tensor | None  # [n_q] the steps j (Qbar(s_j, a_j) is read), flat; None when q_taken is not read
    v_every_row: bool = False  # v_index is exactly arange(B * K), every row in order (take_rows, put_rows)
    operator: TraceOperator | None = None  # the operator whose traces these are

    def complete(self, data: SequenceSamples, next_values: th.Tensor, q_taken: th.Tensor | None = None) -> TraceResult:
        """
        The operator's targets (:meth:`~sb3_t4.operators.TraceOperator.complete`) from the values on the plan's rows,
        in the order of the indices: ``V(s_{i+1})`` at :attr:`v_index` ``[n_v(, N)]`` and ``Qbar(s_j, a_j)`` at
        :attr:`q_index` ``[n_q(, N)]`` (``None`` when the operator does not read it). A ``closed_form`` operator takes
        the one bootstrap value per segment as it is; the others get ``[B, K(, N)]`` values, NaN on the rows not read.
        """
        op = self.operator
        assert op is not None, "a plan of plan_rows knows its operator"
        rewards, terminations, mask = data.rewards, data.terminations, data.mask
        if op.closed_form:
            return op.complete(self.traces, rewards, terminations, mask, lengths=self.lengths, last_values=next_values)
        shape = (mask.shape[0], mask.shape[1])
        values = put_rows(shape, self.v_index, next_values, every_row=self.v_every_row)
        steps = None if self.q_index is None or q_taken is None else put_rows(shape, self.q_index, q_taken)
        return op.complete(self.traces, rewards, terminations, mask, values, steps, self.lengths)


def with_steps(
    rows: SegmentRows, plan: TargetPlan, data: SequenceSamples, observations: th.Tensor, actions: th.Tensor
) -> tuple[th.Tensor, th.Tensor, RowSet | None]:
    """
    One batch of pairs for a critic pass: ``(observations, actions)`` (the bootstrap rows' ``(s_{i+1}, a~)``), then
    ``(s_j, a_j)`` at the steps the traces reach, one per stored step, when the operator reads ``Qbar`` (``th.cat``
    also joins :class:`~sb3_t4.buffers.DictObs`, key by key).

    :return: the observations and actions, and the steps' :class:`RowSet` (``None`` without ``Qbar``): the pass's values
        past ``actions.shape[0]`` are the steps', which ``steps.back`` puts in the order of :attr:`TargetPlan.q_index`
    """
    if plan.q_index is None:
        return observations, actions, None
    steps = rows.select(plan.q_index)
    return th.cat([observations, steps.take(data.observations)]), th.cat([actions, steps.take(data.actions)]), steps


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
        v_index = th.arange(batch, device=coefs.device)  # b * 1 + 0: every row, in order
        return TargetPlan(traces, lengths, v_index, no_rows if reads_q else None, v_every_row=True, operator=operator)
    lengths = effective_lengths(coefs)  # [B]
    index = th.arange(k, device=coefs.device)[None, :]  # [1, K]
    every_row = False
    if operator.bootstrap_all:
        v_index = flat_rows(index < lengths[:, None])
        every_row = v_index.numel() == batch * k  # (flat_rows is sorted and distinct: all B * K of them is arange)
    else:
        v_index = th.arange(batch, device=coefs.device) * k + (lengths - 1)  # B < B * K entries (K > 1 here)
    q_index = flat_rows((index >= 1) & (index < lengths[:, None])) if reads_q else None
    return TargetPlan(traces, lengths, v_index, q_index, v_every_row=every_row, operator=operator)
