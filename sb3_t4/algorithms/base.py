"""
What every multi-step backbone shares, whatever its action space: the operator set-up, staging ``log beta`` of each
executed action for the buffer, choosing the rows the operator reads, the trace statistics and persistence.

The continuous-action part (Box densities, the stacked twin-critic pass) is :mod:`sb3_t4.algorithms.continuous`,
the discrete one (epsilon-greedy densities, greedy targets) :mod:`sb3_t4.algorithms.discrete`.
"""

from __future__ import annotations

import pathlib
from abc import abstractmethod
from typing import TYPE_CHECKING, Any

import numpy as np
import torch as th
from stable_baselines3.common.buffers import ReplayBuffer
from stable_baselines3.common.noise import ActionNoise

from sb3_t4.buffers import SequenceReplayBuffer, SequenceSamples
from sb3_t4.operators import (
    TraceOperator,
    TraceResult,
    check_disagreement,
    check_lambda,
    effective_lengths,
    later_valid,
    make_operator,
    operator_class,
)

__all__ = ["MultiStepMixin", "scatter_rows", "successor_to_step"]

if TYPE_CHECKING:
    # The mixin is always combined with an SB3 off-policy algorithm, whose attributes and methods it uses
    from stable_baselines3.common.off_policy_algorithm import OffPolicyAlgorithm as _Host
else:
    _Host = object


class MultiStepMixin(_Host):
    """
    The multi-step part of :class:`~sb3_t4.SACMultiStep`, :class:`~sb3_t4.TD3MultiStep`,
    :class:`~sb3_t4.DQNMultiStep` and :class:`~sb3_t4.QRDQNMultiStep`, placed before the SB3 algorithm in the bases.

    - builds the trace operator with the algorithm's own ``gamma``;
    - stages ``log beta(a | s)`` of every executed action, stored in the buffer beside it;
    - picks the rows of a segment the operator will read;
    - logs ``train/trace_length``, ``train/trace_coef`` and, for T4, ``train/disagreement``.

    A backbone implements :meth:`_sample_with_log_prob` (through the continuous or discrete mixin) and
    :meth:`_multistep_target`.
    """

    operator: str | TraceOperator
    cap_length: int
    lambda_: float
    disagreement: str
    trace_operator: TraceOperator
    replay_buffer: SequenceReplayBuffer | None

    def _init_multistep(
        self,
        operator: str | TraceOperator,
        cap_length: int,
        lambda_: float,
        disagreement: str,
        gamma: float,
        buffer_size: int,
        n_steps: int,
        replay_buffer_class: type[ReplayBuffer] | None,
        replay_buffer_kwargs: dict[str, Any] | None,
    ) -> tuple[type[ReplayBuffer], dict[str, Any]]:
        """
        Validate and keep the multi-step arguments shared by every backbone (called before the
        backbone's ``__init__``).

        :return: the replay buffer class and kwargs to hand to SB3 (``segment_length`` set to ``cap_length``)
        """
        operator_class(operator)
        if not isinstance(cap_length, (int, np.integer)) or isinstance(cap_length, bool) or cap_length < 1:
            raise ValueError(f"cap_length must be an integer >= 1, got {cap_length!r}")
        if cap_length >= buffer_size:
            raise ValueError(f"cap_length ({cap_length}) must be smaller than buffer_size ({buffer_size})")
        check_lambda(lambda_)
        check_disagreement(disagreement)
        if isinstance(operator, TraceOperator):
            make_operator(operator, gamma)  # gamma check
        if n_steps != 1:
            raise ValueError(
                f"n_steps={n_steps}: SB3's own n-step returns cannot be combined with a trace operator; "
                f"use operator='nstep' with cap_length={n_steps} instead"
            )
        if replay_buffer_class is None:
            replay_buffer_class = SequenceReplayBuffer
        elif not (isinstance(replay_buffer_class, type) and issubclass(replay_buffer_class, SequenceReplayBuffer)):
            raise ValueError(f"replay_buffer_class must be SequenceReplayBuffer or a subclass, got {replay_buffer_class!r}")
        kwargs = dict(replay_buffer_kwargs or {})
        if kwargs.get("segment_length", cap_length) != cap_length:
            raise ValueError(
                f"replay_buffer_kwargs['segment_length'] ({kwargs['segment_length']}) differs from cap_length ({cap_length}); "
                "the algorithm owns the segment length: set cap_length only"
            )
        kwargs["segment_length"] = cap_length
        self.operator = operator
        self.cap_length = int(cap_length)
        self.lambda_ = float(lambda_)
        self.disagreement = disagreement
        return replay_buffer_class, kwargs

    def _setup_model(self) -> None:
        super()._setup_model()
        self._build_operator()

    def _build_operator(self) -> None:
        self.trace_operator = make_operator(
            self.operator, self.gamma, self.lambda_, strict=False, disagreement=self.disagreement
        )
        self._reset_trace_stats()

    # ------------------------------------------------------------------ collection

    def _sample_action(
        self, learning_starts: int, action_noise: ActionNoise | None = None, n_envs: int = 1
    ) -> tuple[np.ndarray, np.ndarray]:
        """As the backbone's, and also stages ``log beta`` of the buffer action (kept until it is stored)."""
        action, buffer_action, log_prob = self._sample_with_log_prob(learning_starts, action_noise, n_envs)
        self._last_log_prob = np.asarray(log_prob, dtype=np.float32).reshape(n_envs)
        return action, buffer_action

    def _host_sample_action(
        self, learning_starts: int, action_noise: ActionNoise | None, n_envs: int
    ) -> tuple[np.ndarray, np.ndarray]:
        """The backbone's own ``_sample_action`` (SB3's), for :meth:`_sample_with_log_prob`."""
        return super()._sample_action(learning_starts, action_noise, n_envs)

    def _in_warmup(self, learning_starts: int) -> bool:
        """Whether SB3 draws the next action uniformly from the action space (its warm-up rule)."""
        use_sde = getattr(self, "use_sde", False) and getattr(self, "use_sde_at_warmup", False)
        return self.num_timesteps < learning_starts and not use_sde

    @abstractmethod
    def _sample_with_log_prob(
        self, learning_starts: int, action_noise: ActionNoise | None, n_envs: int
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(action, buffer_action, log beta(buffer_action | s) [n_envs])``, NaN where the density is unknown."""

    def _store_transition(self, replay_buffer: ReplayBuffer, *args: Any, **kwargs: Any) -> None:
        if isinstance(replay_buffer, SequenceReplayBuffer):
            replay_buffer.stage_log_prob(getattr(self, "_last_log_prob", None))
        super()._store_transition(replay_buffer, *args, **kwargs)

    def _observation_tensor(self) -> th.Tensor:
        """The observation the policy saw (normalised when VecNormalize is used), as a tensor."""
        obs_tensor, _ = self.policy.obs_to_tensor(self._last_obs)  # type: ignore[arg-type]
        return obs_tensor  # type: ignore[return-value]

    # ------------------------------------------------------------------ training

    @abstractmethod
    def _multistep_target(self, data: SequenceSamples, ent_coef: th.Tensor | None = None) -> TraceResult:
        """
        The operator's target for each segment of ``data``, without gradient.

        :param data: ``[B, K]`` segments from the buffer
        :param ent_coef: SAC's entropy coefficient (``None`` for the backbones without one)
        :return: the operator's result; ``targets`` is ``[B]``, or ``[B, N]`` for a critic with ``N`` quantiles
        """

    def _target_rows(self, traces: th.Tensor) -> tuple[th.Tensor, th.Tensor | None]:
        """
        Which rows the operator will read: ``next_values`` at ``i < E`` (only ``i = E - 1``
        when the operator bootstraps at the last step only) and ``q_taken`` at ``1 <= j < E``,
        with ``E`` the effective length. Both ``[B, K]`` bool.
        """
        lengths = effective_lengths(traces)  # [B]
        index = th.arange(traces.shape[1], device=traces.device)[None, :]  # [1, K]
        if self.trace_operator.bootstrap_all:
            v_rows = index < lengths[:, None]
        else:
            v_rows = index == (lengths[:, None] - 1)
        q_rows = None
        if "q_taken" in self.trace_operator.reads:
            q_rows = (index >= 1) & (index < lengths[:, None])
        return v_rows, q_rows

    def _reset_trace_stats(self) -> None:
        self._trace_stats = {"length": [], "coef_sum": 0.0, "coef_count": 0, "p_sum": 0.0, "p_count": 0}

    def _accumulate_trace_stats(self, result: TraceResult, mask: th.Tensor) -> None:
        later = later_valid(mask)
        stats = self._trace_stats
        stats["length"].append(result.lengths.float().mean().item())
        stats["coef_sum"] += result.traces[later].sum().item()
        stats["coef_count"] += int(later.sum().item())
        if result.disagreement is not None:
            stats["p_sum"] += result.disagreement[later].sum().item()
            stats["p_count"] += int(later.sum().item())

    def _record_trace_stats(self) -> None:
        stats = self._trace_stats
        if stats["length"]:
            self.logger.record("train/trace_length", float(np.mean(stats["length"])))
        if stats["coef_count"] > 0:
            self.logger.record("train/trace_coef", stats["coef_sum"] / stats["coef_count"])
        if stats["p_count"] > 0:
            self.logger.record("train/disagreement", stats["p_sum"] / stats["p_count"])
        self._reset_trace_stats()

    # ------------------------------------------------------------------ persistence

    def load_replay_buffer(self, path: str | pathlib.Path | Any, truncate_last_traj: bool = True) -> None:
        """As SB3's, and checks that the buffer is a :class:`SequenceReplayBuffer` with ``segment_length == cap_length``."""
        super().load_replay_buffer(path, truncate_last_traj)
        buffer = self.replay_buffer
        if not isinstance(buffer, SequenceReplayBuffer):
            raise ValueError(f"expected a SequenceReplayBuffer, loaded {type(buffer).__name__}")
        if buffer.segment_length != self.cap_length:
            raise ValueError(
                f"the loaded buffer's segment_length ({buffer.segment_length}) differs from cap_length ({self.cap_length})"
            )

    def _excluded_save_params(self) -> list[str]:
        return [*super()._excluded_save_params(), "trace_operator", "_trace_stats", "_last_log_prob"]


def scatter_rows(rows: th.Tensor, values: th.Tensor) -> th.Tensor:
    """``[B, K, *extra]`` tensor holding ``values`` (``[n, *extra]``) at the ``True`` entries of ``rows`` and NaN elsewhere."""
    out = th.full((*rows.shape, *values.shape[1:]), float("nan"), dtype=values.dtype, device=values.device)
    out[rows] = values
    return out


def successor_to_step(mask: th.Tensor, successor_values: th.Tensor) -> th.Tensor:
    """
    Re-index per-transition values of the successor ``(s_{i+1}, a_{i+1})``, given on the valid
    rows ``i`` of ``mask`` (``[n_valid, *extra]``), to step ``j = i + 1``: ``[B, K, *extra]``,
    NaN at column 0 and wherever no valid row supplies the value.
    """
    shifted = scatter_rows(mask, successor_values)
    out = th.full_like(shifted, float("nan"))
    out[:, 1:] = shifted[:, :-1]
    return out
