"""What the multi-step backbones share: operator set-up, behaviour log-probabilities, logging."""

from __future__ import annotations

import inspect
import pathlib
from typing import Any

import numpy as np
import torch as th
from stable_baselines3.common.buffers import ReplayBuffer
from stable_baselines3.common.noise import ActionNoise

from sb3_t4.behaviour import is_gaussian_noise, noise_gaussian, uniform_log_prob, uniform_plus_noise_log_prob
from sb3_t4.buffers import SequenceReplayBuffer, SequenceSamples
from sb3_t4.operators import (
    DISAGREEMENTS,
    OPERATORS,
    TraceOperator,
    TraceResult,
    effective_lengths,
    later_valid,
    make_operator,
)


def operator_class(operator: str | TraceOperator) -> type[TraceOperator]:
    """The class behind an operator name or instance (ValueError listing the names otherwise)."""
    if isinstance(operator, TraceOperator):
        return type(operator)
    if isinstance(operator, str) and operator in OPERATORS:
        return OPERATORS[operator]
    raise ValueError(f"Unknown operator {operator!r}: expected one of {sorted(OPERATORS)} or a TraceOperator instance")


class MultiStepMixin:
    """
    Shared by :class:`~sb3_t4.SACMultiStep` and :class:`~sb3_t4.TD3MultiStep`.

    - builds the trace operator with the algorithm's own ``gamma``;
    - records ``log beta(a | s)`` of every executed action (stored in the buffer beside it);
    - logs ``train/trace_length``, ``train/trace_coef`` and, for T4, ``train/disagreement``.

    A backbone implements :meth:`_policy_log_prob` (the behaviour density after warm-up)
    and :meth:`_multistep_target`.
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
        if not 0.0 <= float(lambda_) <= 1.0:
            raise ValueError(f"lambda_ must be in [0, 1], got {lambda_}")
        if disagreement not in DISAGREEMENTS:
            raise ValueError(f"Unknown disagreement {disagreement!r}: expected one of {DISAGREEMENTS}")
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
        super()._setup_model()  # type: ignore[misc]
        self._build_operator()

    def _build_operator(self) -> None:
        cls = operator_class(self.operator)
        options: dict[str, Any] = {}
        if "disagreement" in _init_parameters(cls):
            options["disagreement"] = self.disagreement
        self.trace_operator = make_operator(self.operator, self.gamma, self.lambda_, **options)  # type: ignore[attr-defined]
        self._reset_trace_stats()

    # ------------------------------------------------------------------ collection

    def _sample_action(
        self, learning_starts: int, action_noise: ActionNoise | None = None, n_envs: int = 1
    ) -> tuple[np.ndarray, np.ndarray]:
        """As the backbone's, and also computes ``log beta`` of the buffer action (kept until it is stored)."""
        warmup = self.num_timesteps < learning_starts and not (self.use_sde and self.use_sde_at_warmup)  # type: ignore[attr-defined]
        action_dim = int(np.prod(self.action_space.shape))  # type: ignore[attr-defined]
        # Read the noise's distribution before it is drawn (Ornstein-Uhlenbeck steps when called)
        noise = None if action_noise is None else noise_gaussian(action_noise, n_envs, action_dim)
        action, buffer_action = super()._sample_action(learning_starts, action_noise, n_envs)  # type: ignore[misc]
        log_prob = self._behaviour_log_prob(buffer_action, warmup, action_noise, noise)
        self._last_log_prob = np.asarray(log_prob, dtype=np.float32).reshape(n_envs)
        return action, buffer_action

    def _behaviour_log_prob(
        self,
        buffer_action: np.ndarray,
        warmup: bool,
        action_noise: ActionNoise | None,
        noise: tuple[np.ndarray, np.ndarray] | None,
    ) -> np.ndarray:
        """
        ``log beta(a | s)`` ``[n_envs]`` of the buffer actions, for Box actions: SB3's uniform
        warm-up draw (plus the action noise, if any), then :meth:`_policy_log_prob`.
        """
        n_envs = buffer_action.shape[0]
        action_dim = int(np.prod(self.action_space.shape))  # type: ignore[attr-defined]
        actions = th.as_tensor(np.asarray(buffer_action, dtype=np.float64).reshape(n_envs, action_dim))
        if not warmup:
            return self._policy_log_prob(actions, action_noise, noise)
        if action_noise is None:
            return uniform_log_prob(n_envs, action_dim)
        if noise is None:
            return np.full(n_envs, np.nan, dtype=np.float32)
        return uniform_plus_noise_log_prob(actions, th.as_tensor(noise[0]), th.as_tensor(noise[1])).numpy()

    def _policy_log_prob(
        self, actions: th.Tensor, action_noise: ActionNoise | None, noise: tuple[np.ndarray, np.ndarray] | None
    ) -> np.ndarray:
        """``log beta(a | s)`` ``[n_envs]`` of the stored actions after warm-up (NaN where unknown)."""
        raise NotImplementedError

    def _store_transition(self, replay_buffer: ReplayBuffer, *args: Any, **kwargs: Any) -> None:
        if isinstance(replay_buffer, SequenceReplayBuffer):
            replay_buffer.stage_log_prob(getattr(self, "_last_log_prob", None))
        super()._store_transition(replay_buffer, *args, **kwargs)  # type: ignore[misc]

    def _observation_tensor(self) -> th.Tensor:
        """The observation the policy saw (normalised when VecNormalize is used), as a tensor."""
        obs_tensor, _ = self.policy.obs_to_tensor(self._last_obs)  # type: ignore[attr-defined]
        return obs_tensor

    # ------------------------------------------------------------------ training helpers

    def _target_rows(self, data: SequenceSamples, traces: th.Tensor) -> tuple[th.Tensor, th.Tensor | None]:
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

    def _target_critic_rows(
        self,
        data: SequenceSamples,
        v_rows: th.Tensor,
        next_actions: th.Tensor,
        q_rows: th.Tensor | None,
    ) -> tuple[th.Tensor, th.Tensor | None]:
        """
        ``min_j Qbar_j`` at ``(s_{i+1}, next_actions)`` on ``v_rows`` and at the stored ``(s_j, a_j)``
        on ``q_rows``, in one stacked pass of the target critic.

        :return: ``[B, K]`` bootstrap Q-values and ``[B, K]`` ``q_taken`` (``None`` without ``q_rows``),
            NaN outside their rows
        """
        obs_rows, action_rows = [data.next_observations[v_rows]], [next_actions]
        if q_rows is not None:
            obs_rows.append(data.observations[q_rows])
            action_rows.append(data.actions[q_rows])
        q_values = th.cat(self.critic_target(th.cat(obs_rows), th.cat(action_rows)), dim=1)  # type: ignore[attr-defined]
        q_min = th.min(q_values, dim=1).values
        n_bootstrap = next_actions.shape[0]
        next_q = scatter_rows(v_rows, q_min[:n_bootstrap])
        q_taken = None if q_rows is None else scatter_rows(q_rows, q_min[n_bootstrap:])
        return next_q, q_taken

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
            self.logger.record("train/trace_length", float(np.mean(stats["length"])))  # type: ignore[attr-defined]
        if stats["coef_count"] > 0:
            self.logger.record("train/trace_coef", stats["coef_sum"] / stats["coef_count"])  # type: ignore[attr-defined]
        if stats["p_count"] > 0:
            self.logger.record("train/disagreement", stats["p_sum"] / stats["p_count"])  # type: ignore[attr-defined]
        self._reset_trace_stats()

    # ------------------------------------------------------------------ persistence

    def load_replay_buffer(self, path: str | pathlib.Path | Any, truncate_last_traj: bool = True) -> None:
        """As SB3's, and checks that the buffer is a :class:`SequenceReplayBuffer` with ``segment_length == cap_length``."""
        super().load_replay_buffer(path, truncate_last_traj)  # type: ignore[misc]
        buffer = self.replay_buffer
        if not isinstance(buffer, SequenceReplayBuffer):
            raise ValueError(f"expected a SequenceReplayBuffer, loaded {type(buffer).__name__}")
        if buffer.segment_length != self.cap_length:
            raise ValueError(
                f"the loaded buffer's segment_length ({buffer.segment_length}) differs from cap_length ({self.cap_length})"
            )

    def _excluded_save_params(self) -> list[str]:
        return [*super()._excluded_save_params(), "trace_operator", "_trace_stats", "_last_log_prob"]  # type: ignore[misc]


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


def _init_parameters(cls: type) -> set[str]:
    return set(inspect.signature(cls.__init__).parameters)


def check_behaviour_noise(operator: str | TraceOperator, action_noise: ActionNoise | None) -> None:
    """Refuse action noise whose density is unknown when the operator reads the behaviour policy."""
    cls = operator_class(operator)
    if "log_mu" in cls.reads and not is_gaussian_noise(action_noise):
        raise ValueError(
            f"operator {cls.name!r} reads the behaviour log-probability, which is unknown for "
            f"{type(action_noise).__name__}; use NormalActionNoise, OrnsteinUhlenbeckActionNoise or no noise"
        )
