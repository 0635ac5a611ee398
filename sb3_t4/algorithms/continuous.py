"""
The continuous-action (Box) part of the multi-step backbones SAC and TD3: ``log beta`` of the stored actions,
including SB3's uniform warm-up and Gaussian action noise, and the stacked pass of the twin target critic.
"""

from __future__ import annotations

from abc import abstractmethod
from typing import cast

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.noise import ActionNoise
from stable_baselines3.common.preprocessing import get_action_dim

from sb3_t4.algorithms.base import MultiStepMixin
from sb3_t4.algorithms.rows import TargetBatch, TargetPlan, take_rows
from sb3_t4.buffers import Observations
from sb3_t4.densities import is_gaussian_noise, noise_gaussian, uniform_log_prob, uniform_plus_noise_log_prob
from sb3_t4.operators import TraceOperator, operator_class

__all__ = ["ContinuousMultiStepMixin", "check_behaviour_noise"]


class ContinuousMultiStepMixin(MultiStepMixin):
    """
    :class:`~sb3_t4.algorithms.base.MultiStepMixin` for Box actions (SAC, TD3).

    ``log beta`` of a buffer action: SB3's uniform warm-up draw on ``[-1, 1]^d`` (convolved with the
    action noise, if any), then the density of the backbone's action selection (:meth:`_act_with_log_prob`), computed
    in the pass that selects the action.
    """

    # the backbone's (SAC's, TD3's)
    critic_target: th.nn.Module  # the twin target critic
    actor: th.nn.Module
    action_space: spaces.Box

    @property
    def _action_shape(self) -> tuple[int, ...]:
        return self.action_space.shape

    def _sample_with_log_prob(
        self, learning_starts: int, action_noise: ActionNoise | None, n_envs: int
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """
        SB3's action selection with ``log beta`` of the buffer action from the same actor pass; operators that never
        read ``log beta`` get NaN and SB3's own ``_sample_action``, at no extra cost.
        """
        action_dim = get_action_dim(self.action_space)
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
        if self.policy.training or self.actor.training:
            self.policy.set_training_mode(False)

    def _scaled_policy_action(self, actions: th.Tensor, action_noise: ActionNoise | None) -> np.ndarray:
        """
        The buffer action (scaled to ``[-1, 1]``) that SB3's ``_sample_action`` makes of the actor's ``actions``: the
        same numpy round trip through the env's bounds as ``predict`` then ``scale_action``, plus the action noise.
        """
        unscaled = self.policy.unscale_action(actions.cpu().numpy().reshape((-1, *self._action_shape)))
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

    @abstractmethod
    def _bootstrap_actions(
        self, batch: TargetBatch, v_index: th.Tensor, next_observations: Observations
    ) -> tuple[th.Tensor, th.Tensor | None]:
        """
        The actions ``a~`` at ``s_{i+1}`` of the bootstrap rows ``v_index`` ``[n_v, d]`` that ``V`` evaluates the
        target critic at, and what ``V`` adds to ``min_k Qbar_k(s_{i+1}, a~)`` (``[n_v]``; ``None`` for nothing).

        :param next_observations: ``s_{i+1}`` of those rows, in their order (``[n_v, *obs]``, or a dict of them)
        """

    def _target_values(self, batch: TargetBatch, plan: TargetPlan) -> tuple[th.Tensor, th.Tensor | None]:
        """
        :meth:`_target_critic` (``min_k Qbar_k``, or TQC's atoms) at ``(s_{i+1}, a~)`` on the bootstrap rows (plus the
        backbone's term, SAC's entropy) and at the stored ``(s_j, a_j)`` on the steps, in one stacked pass of the target
        critic.
        """
        data, rows = batch.data, batch.rows
        # once per stored step where the segments share steps (chunks; without them, every row as it is)
        v_rows, v_back = rows.distinct(plan.v_index)
        # (v_back is None: the rows are v_index itself, in its order, so the plan's guarantee holds for them)
        observations = take_rows(data.next_observations, v_rows, every_row=plan.v_every_row and v_back is None)
        next_actions, extra = self._bootstrap_actions(batch, v_rows, observations)
        actions = next_actions
        q_back = None
        if plan.q_index is not None:  # (th.cat also joins DictObs, key by key)
            q_rows, q_back = rows.distinct(plan.q_index)
            observations = th.cat([cast(th.Tensor, observations), cast(th.Tensor, take_rows(data.observations, q_rows))])
            actions = th.cat([actions, cast(th.Tensor, take_rows(data.actions, q_rows))])
        values = self._target_critic(cast(th.Tensor, observations), actions)
        n_bootstrap = next_actions.shape[0]
        bootstrap = values[:n_bootstrap]
        if extra is not None:  # (on every atom of a distributional critic)
            bootstrap = bootstrap + extra.reshape(-1, *([1] * (bootstrap.dim() - 1)))
        q_taken = None if plan.q_index is None else values[n_bootstrap:]
        return _back(bootstrap, v_back), None if q_taken is None else _back(q_taken, q_back)

    def _target_critic(self, observations: th.Tensor, actions: th.Tensor) -> th.Tensor:
        """The target critic's value at ``(s, a)``: ``min_k Qbar_k`` of the twin target critic ``[n]`` (SAC, TD3)."""
        return th.min(th.cat(self.critic_target(observations, actions), dim=1), dim=1).values


def _back(values: th.Tensor, inverse: th.Tensor | None) -> th.Tensor:
    """Values computed once per stored step, back in the order of the rows they were reduced from."""
    return values if inverse is None else values[inverse]


def check_behaviour_noise(operator: str | TraceOperator, action_noise: ActionNoise | None) -> None:
    """Refuse action noise whose density is unknown when the operator reads the behaviour policy."""
    cls = operator_class(operator)
    if "log_mu" in cls.reads and not is_gaussian_noise(action_noise):
        raise ValueError(
            f"operator {cls.name!r} reads the behaviour log-probability, which is unknown for "
            f"{type(action_noise).__name__}; use NormalActionNoise, OrnsteinUhlenbeckActionNoise or no noise"
        )
