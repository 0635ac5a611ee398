"""
The continuous-action (Box) part of the multi-step backbones SAC and TD3: ``log beta`` of the stored actions,
including SB3's uniform warm-up and Gaussian action noise, and the stacked pass of the twin target critic.
"""

from __future__ import annotations

from abc import abstractmethod
from typing import NamedTuple

import numpy as np
import torch as th
from stable_baselines3.common.noise import ActionNoise

from sb3_t4.algorithms.base import MultiStepMixin, flat_rows, last_rows, put_rows, take_rows
from sb3_t4.buffers import SequenceSamples
from sb3_t4.densities import is_gaussian_noise, noise_gaussian, uniform_log_prob, uniform_plus_noise_log_prob
from sb3_t4.operators import NStep, TraceOperator, TraceResult, Traces, nstep_return_from_last, operator_class

__all__ = ["ContinuousMultiStepMixin", "TargetRows", "check_behaviour_noise"]


class TargetRows(NamedTuple):
    """The rows a target evaluates (:meth:`ContinuousMultiStepMixin._target_plan`)."""

    traces: Traces | None  # None: the closed-form n-step return (no traces drawn, no [B, K] values)
    v_rows: th.Tensor | None  # [B, K] bool, the bootstrap rows (None with the closed-form n-step return)
    q_rows: th.Tensor | None  # [B, K] bool, the rows of q_taken (None when the operator does not read it)
    lengths: th.Tensor  # [B] effective lengths
    v_index: th.Tensor  # the bootstrap rows, flat (flat_rows order)


class ContinuousMultiStepMixin(MultiStepMixin):
    """
    :class:`~sb3_t4.algorithms.base.MultiStepMixin` for Box actions (SAC, TD3).

    ``log beta`` of a buffer action: SB3's uniform warm-up draw on ``[-1, 1]^d`` (convolved with the
    action noise, if any), then the density of the backbone's action selection (:meth:`_act_with_log_prob`), computed
    in the pass that selects the action.
    """

    critic_target: th.nn.Module  # the backbone's twin target critic (SAC's, TD3's)

    def _sample_with_log_prob(
        self, learning_starts: int, action_noise: ActionNoise | None, n_envs: int
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """
        SB3's action selection with ``log beta`` of the buffer action from the same actor pass; operators that never
        read ``log beta`` get NaN and SB3's own ``_sample_action``, at no extra cost.
        """
        action_dim = int(np.prod(self.action_space.shape))  # type: ignore[arg-type]
        if not self.trace_operator.reads_behaviour:
            action, buffer_action = self._host_sample_action(learning_starts, action_noise, n_envs)
            return action, buffer_action, np.full(n_envs, np.nan, dtype=np.float32)
        # Read the noise's distribution before it is drawn (Ornstein-Uhlenbeck steps when called)
        noise = None if action_noise is None else noise_gaussian(action_noise, n_envs, action_dim)
        if not self._in_warmup(learning_starts):
            buffer_action, log_prob = self._act_with_log_prob(action_noise, noise)
            return self.policy.unscale_action(buffer_action), buffer_action, log_prob
        action, buffer_action = self._host_sample_action(learning_starts, action_noise, n_envs)
        if action_noise is None:
            return action, buffer_action, uniform_log_prob(n_envs, action_dim)
        if noise is None:
            return action, buffer_action, np.full(n_envs, np.nan, dtype=np.float32)
        actions = th.as_tensor(np.asarray(buffer_action, dtype=np.float64).reshape(n_envs, action_dim))
        log_prob = uniform_plus_noise_log_prob(actions, th.as_tensor(noise[0]), th.as_tensor(noise[1])).numpy()
        return action, buffer_action, log_prob

    def _evaluation_mode(self) -> None:
        """
        ``policy.set_training_mode(False)``, skipped when the policy and its actor are in evaluation mode already:
        SB3's ``collect_rollouts`` has just set it before every action, and another call walks every module again
        (about 0.1 ms per env step on CPU).
        """
        if self.policy.training or self.actor.training:  # type: ignore[attr-defined]
            self.policy.set_training_mode(False)

    def _scaled_policy_action(self, actions: th.Tensor, action_noise: ActionNoise | None) -> np.ndarray:
        """
        The buffer action (scaled to ``[-1, 1]``) that SB3's ``_sample_action`` makes of the actor's ``actions``: the
        same numpy round trip through the env's bounds as ``predict`` then ``scale_action``, plus the action noise.
        """
        unscaled = self.policy.unscale_action(actions.cpu().numpy().reshape((-1, *self.action_space.shape)))  # type: ignore[misc]
        scaled = self.policy.scale_action(unscaled)
        if action_noise is not None:
            scaled = np.clip(scaled + action_noise(), -1, 1)
        return scaled

    @abstractmethod
    def _act_with_log_prob(
        self, action_noise: ActionNoise | None, noise: tuple[np.ndarray, np.ndarray] | None
    ) -> tuple[np.ndarray, np.ndarray]:
        """
        One actor pass at the current observation: the buffer action ``[n_envs, d]`` drawn as SB3's ``_sample_action``
        draws it after warm-up (the same random numbers) and its ``log beta`` ``[n_envs]`` (NaN where unknown).

        :param noise: mean and std ``[n_envs, d]`` of the action noise's next draw (``None`` without noise)
        """

    def _closed_form_nstep(self) -> bool:
        """
        Whether the target is the built-in uncorrected n-step return, which reads ``V`` at the last valid step of
        each segment only: the target then evaluates that one row per segment and takes the return in closed form,
        without the ``[B, K]`` book-keeping of the general path (same targets).
        """
        return type(self.trace_operator) is NStep

    def _target_plan(self, mask: th.Tensor, log_pi: th.Tensor | None, log_mu: th.Tensor | None) -> TargetRows:
        """The operator's traces and the rows of the values it reads, for the segments of the bool ``mask`` [B, K]."""
        if self._closed_form_nstep():
            lengths, v_index = last_rows(mask)
            return TargetRows(None, None, None, lengths, v_index)
        traces = self.trace_operator.traces(mask, log_pi=log_pi, log_mu=log_mu)
        v_rows, q_rows, lengths = self._target_rows(traces.coefs)
        return TargetRows(traces, v_rows, q_rows, lengths, flat_rows(v_rows))

    def _complete_target(
        self, data: SequenceSamples, rows: TargetRows, values: th.Tensor, q_taken: th.Tensor | None
    ) -> TraceResult:
        """The targets, given the bootstrap values ``values`` ``[n]`` at ``rows.v_index`` and ``q_taken``."""
        op = self.trace_operator
        if rows.traces is None:  # the closed-form n-step return
            targets = nstep_return_from_last(data.rewards, data.terminations, rows.lengths, values, op.gamma)
            return TraceResult(targets, rows.lengths, op.traces(data.mask).coefs, None)
        next_values = put_rows((data.mask.shape[0], data.mask.shape[1]), rows.v_index, values)
        return op.complete(rows.traces, data.rewards, data.terminations, data.mask, next_values, q_taken, rows.lengths)

    def _target_critic_rows(
        self, data: SequenceSamples, v_index: th.Tensor, next_actions: th.Tensor, q_rows: th.Tensor | None
    ) -> tuple[th.Tensor, th.Tensor | None]:
        """
        ``min_j Qbar_j`` at ``(s_{i+1}, next_actions)`` on the bootstrap rows ``v_index`` (flat, :func:`flat_rows`) and
        at the stored ``(s_j, a_j)`` on ``q_rows``, in one stacked pass of the target critic.

        :return: the bootstrap Q-values ``[n]`` (in the order of ``v_index``) and ``q_taken`` ``[B, K]`` (``None``
            without ``q_rows``, NaN outside them)
        """
        obs_rows, action_rows = take_rows(data.next_observations, v_index), next_actions
        q_index = None
        if q_rows is not None:
            q_index = flat_rows(q_rows)
            obs_rows = th.cat([obs_rows, take_rows(data.observations, q_index)])
            action_rows = th.cat([action_rows, take_rows(data.actions, q_index)])
        q_values = th.cat(self.critic_target(obs_rows, action_rows), dim=1)
        q_min = th.min(q_values, dim=1).values
        n_bootstrap = next_actions.shape[0]
        q_taken = None if q_index is None else put_rows(tuple(q_rows.shape), q_index, q_min[n_bootstrap:])
        return q_min[:n_bootstrap], q_taken


def check_behaviour_noise(operator: str | TraceOperator, action_noise: ActionNoise | None) -> None:
    """Refuse action noise whose density is unknown when the operator reads the behaviour policy."""
    cls = operator_class(operator)
    if "log_mu" in cls.reads and not is_gaussian_noise(action_noise):
        raise ValueError(
            f"operator {cls.name!r} reads the behaviour log-probability, which is unknown for "
            f"{type(action_noise).__name__}; use NormalActionNoise, OrnsteinUhlenbeckActionNoise or no noise"
        )
