"""CrossQ (sb3-contrib) with multi-step targets from a trace operator (T4 by default)."""

from __future__ import annotations

from typing import Any, ClassVar

import numpy as np
import torch as th
from gymnasium import spaces
from sb3_contrib import CrossQ
from sb3_contrib.crossq.policies import CrossQPolicy
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.torch_layers import CombinedExtractor
from stable_baselines3.common.type_aliases import Schedule
from torch.nn import functional as F

from sb3_t4.algorithms.continuous import SoftActorMixin
from sb3_t4.algorithms.rows import take_rows
from sb3_t4.buffers import SequenceSamples
from sb3_t4.operators import TraceResult

__all__ = ["CrossQMultiStep", "MultiInputPolicy"]


class MultiInputPolicy(CrossQPolicy):
    """
    sb3-contrib's ``CrossQPolicy`` for ``Dict`` observation spaces: SB3's ``CombinedExtractor`` (every key flattened,
    or its image encoded, then concatenated) before the batch-renormalised actor and critics, as SAC's
    ``MultiInputPolicy`` is SAC's policy with that extractor. sb3-contrib's CrossQ offers ``MlpPolicy`` only.
    """

    def __init__(
        self, observation_space: spaces.Space, action_space: spaces.Box, lr_schedule: Schedule, **kwargs: Any
    ) -> None:
        kwargs.setdefault("features_extractor_class", CombinedExtractor)
        super().__init__(observation_space, action_space, lr_schedule, **kwargs)


class CrossQMultiStep(SoftActorMixin, CrossQ):
    """
    CrossQ (Bhatt et al., 2024, "CrossQ: Batch Normalization in Deep Reinforcement Learning for Greater Sample
    Efficiency and Simplicity"; sb3-contrib's ``CrossQ``) whose critic target is a multi-step trace operator over
    segments of replayed experience: T4 (Time To Truncate Trajectory, "Stochastic Truncation for Multi-Step
    Off-Policy RL"), Retrace, Peng's Q(lambda), uncorrected n-step or one-step.

    CrossQ has no target networks: its critics, with batch renormalisation, evaluate ``Q(s, a)`` and the bootstrap
    values in one forward pass, so that the batch statistics are those of both. Here that pass holds every pair the
    target reads (docs/operators.md, section 2): the ``B`` pairs ``(s_0, a_0)`` of the loss, then ``(s_{i+1}, a~)`` at
    each bootstrap row and ``(s_j, a_j)`` at each step the traces reach, each once per segment that reads it; the batch
    statistics (and the running statistics they update) are those of all of them. ``V(s) = min_k Q_k(s, a~) -
    alpha log pi(a~ | s)`` and ``Qbar(s_j, a_j) = min_k Q_k(s_j, a_j)`` are read off that pass, without gradient.
    With ``operator="one_step"`` this is exactly CrossQ's pass and target, with ``operator="nstep", cap_length=n``
    exactly CrossQ's ``n_steps=n``: one bootstrap row per segment.

    Everything else is CrossQ: the actor (a squashed Gaussian with batch renormalisation, in evaluation mode for the
    bootstrap actions and the densities, as CrossQ samples its next actions) and the entropy coefficient are updated
    at ``s_0`` every ``policy_delay`` updates, and the optimizers are sb3-contrib's (Adam with betas (0.5, 0.999)).
    The traces and T4's disagreement are SAC's (the same actor family): ``log_pi`` is the current actor's log-density
    of the stored action, ``log beta`` the density recorded when the action was chosen. gSDE and extra action noise
    make the behaviour density unknown; they are refused for the operators that read it.

    :param operator: Name of a registered operator (``"t4"``, ``"retrace"``, ``"pql"``, ``"nstep"``, ``"one_step"``
        or a user-registered one) or a :class:`~sb3_t4.operators.TraceOperator` instance whose ``gamma`` equals
        ``gamma``
    :param cap_length: ``K``, the maximum segment length (default 5, the paper's Table 3)
    :param lambda_: Trace decay in [0, 1] (default 0.7, the paper's Table 3; ignored by ``one_step`` and ``nstep``)
    :param operator_kwargs: The operator's own options (T4: ``dict(disagreement="paper")``, the default, or
        ``dict(disagreement="coupling")``); ``disagreement=`` itself, sb3_t4 0.1.0's argument, is deprecated
    :param chunk_length: ``C``, sequence sampling (default 1, independent segments): a batch is drawn as chunks of
        ``C`` consecutive starts and the actor's inputs of the target are evaluated once per stored step (the critic's
        rows stay one per segment: their batch statistics count every segment; docs/operators.md, section 1)

    :param policy_delay: CrossQ's: the actor (and the entropy coefficient) are updated every ``policy_delay`` critic
        updates (default 3, as sb3-contrib's and the zoo's MuJoCo entries)

    The remaining parameters are CrossQ's, unchanged (see :class:`sb3_contrib.CrossQ`), except ``n_steps``, which must
    stay 1 (use ``operator="nstep"`` instead), and ``replay_buffer_class``, which must be a
    :class:`~sb3_t4.SequenceReplayBuffer`. ``policy`` may also be ``"MultiInputPolicy"`` (:class:`MultiInputPolicy`),
    for ``Dict`` observations.
    """

    policy_aliases: ClassVar[dict[str, type[BasePolicy]]] = {**CrossQ.policy_aliases, "MultiInputPolicy": MultiInputPolicy}
    policy: CrossQPolicy
    _default_tb_log_name = "CrossQMultiStep"

    def train(self, gradient_steps: int, batch_size: int = 64) -> None:
        """
        As :meth:`sb3_contrib.CrossQ.train`, except that the critic's joint forward pass and the target come from
        :meth:`_critic_pass`.
        """
        self.policy.set_training_mode(True)
        optimizers = [self.actor.optimizer, self.critic.optimizer]
        if self.ent_coef_optimizer is not None:
            optimizers += [self.ent_coef_optimizer]
        self._update_learning_rate(optimizers)

        ent_coef_losses, ent_coefs = [], []
        actor_losses, critic_losses = [], []

        for _ in range(gradient_steps):
            self._n_updates += 1
            replay_data = self._sample_segments(batch_size)
            observations = replay_data.observations[:, 0]

            if self.use_sde:
                self.actor.reset_noise()

            if self.log_ent_coef is not None:
                ent_coef = th.exp(self.log_ent_coef.detach())
            else:
                ent_coef = self.ent_coef_tensor
            ent_coefs.append(ent_coef.item())

            current_q_values, result = self._critic_pass(replay_data, ent_coef)
            target_q_values = result.targets.reshape(-1, 1)
            self._accumulate_trace_stats(result, replay_data.mask)

            critic_loss = 0.5 * sum(F.mse_loss(current_q, target_q_values) for current_q in current_q_values)
            assert isinstance(critic_loss, th.Tensor)
            critic_losses.append(critic_loss.item())

            self.critic.optimizer.zero_grad()
            critic_loss.backward()
            self.critic.optimizer.step()

            # Delayed policy updates
            if self._n_updates % self.policy_delay == 0:
                # Sample action according to policy and update actor BN stats
                self.actor.set_bn_training_mode(True)
                actions_pi, log_prob = self.actor.action_log_prob(observations)
                log_prob = log_prob.reshape(-1, 1)
                self.actor.set_bn_training_mode(False)

                if self.ent_coef_optimizer is not None and self.log_ent_coef is not None:
                    assert isinstance(self.target_entropy, float)
                    ent_coef_loss = -(self.log_ent_coef * (log_prob + self.target_entropy).detach()).mean()
                    ent_coef_losses.append(ent_coef_loss.item())

                    self.ent_coef_optimizer.zero_grad()
                    ent_coef_loss.backward()
                    self.ent_coef_optimizer.step()

                self.critic.set_bn_training_mode(False)
                q_values_pi = th.cat(self.critic(observations, actions_pi), dim=1)
                min_qf_pi, _ = th.min(q_values_pi, dim=1, keepdim=True)
                actor_loss = (ent_coef * log_prob - min_qf_pi).mean()
                actor_losses.append(actor_loss.item())

                self.actor.optimizer.zero_grad()
                actor_loss.backward()
                self.actor.optimizer.step()

        self.logger.record("train/n_updates", self._n_updates, exclude="tensorboard")
        self.logger.record("train/ent_coef", np.mean(ent_coefs))
        if len(actor_losses) > 0:
            self.logger.record("train/actor_loss", np.mean(actor_losses))
        self.logger.record("train/critic_loss", np.mean(critic_losses))
        if len(ent_coef_losses) > 0:
            self.logger.record("train/ent_coef_loss", np.mean(ent_coef_losses))
        self._record_trace_stats()

    def _critic_pass(self, data: SequenceSamples, ent_coef: th.Tensor) -> tuple[th.Tensor, TraceResult]:
        """
        CrossQ's joint forward pass of one update and its target, for every value the operator reads
        (docs/operators.md, section 2): the critics, their batch renormalisation in training mode, at the ``B`` pairs
        ``(s_0, a_0)``, then at ``(s_{i+1}, a~)`` on the bootstrap rows and at ``(s_j, a_j)`` on the steps the traces
        reach, in that order and once per segment; ``V(s_{i+1}) = min_k Q_k(s_{i+1}, a~) - alpha log pi(a~ | s_{i+1})``
        and ``Qbar(s_j, a_j) = min_k Q_k(s_j, a_j)`` are the pass's values, detached.

        :param data: ``[B, K]`` segments from the buffer
        :param ent_coef: ``alpha``
        :return: ``Q_k(s_0, a_0)`` ``[n_critics, B, 1]`` with gradient, and the operator's result (``targets`` ``[B]``)
        """
        rows = self._segment_rows(data)  # the actor's rows: one per stored step with chunks
        with th.no_grad():
            # The actor in evaluation mode for its batch renormalisation (running statistics), as CrossQ samples a~
            self.actor.set_bn_training_mode(False)
            # The target policy pi at s_1 .. s_{L-1} (operators that read it): the current actor's log pi(a_j | s_j)
            policy, log_pi = self._target_policy(rows, data)
            plan = self._plan_rows(rows, data, log_pi)  # the bootstrap rows and the steps those traces reach
            # Select action according to policy: a~ at s_{i+1} of every bootstrap row, drawn once per stored step (from
            # pi's distribution when it was evaluated: one draw per valid row; with gSDE, from its latent features)
            if policy is None:
                bootstrap = rows.select(plan.v_index, every_row=plan.v_every_row)
                mean, log_std, dist_kwargs = self.actor.get_action_dist_params(bootstrap.take(data.next_observations))
                next_actions, next_log_prob = self.actor.action_dist.log_prob_from_params(mean, log_std, **dist_kwargs)
                next_actions, next_log_prob = bootstrap.back(next_actions), bootstrap.back(next_log_prob)
            else:
                keep = rows.position(plan.v_index)
                draws = policy.sample()
                next_actions = draws[keep]
                next_log_prob = policy.log_prob(draws, policy.gaussian_actions)[keep]

        # Joint forward pass of obs/next_obs and actions/next_state_actions (and the steps' obs/actions): the batch
        # statistics are those of every pair the update evaluates, each once per segment (th.cat also joins DictObs)
        all_obs: list[Any] = [data.observations[:, 0], take_rows(data.next_observations, plan.v_index, plan.v_every_row)]
        all_actions = [data.actions[:, 0], next_actions]
        if plan.q_index is not None:
            all_obs.append(take_rows(data.observations, plan.q_index))
            all_actions.append(take_rows(data.actions, plan.q_index))
        # Update critic BN stats
        self.critic.set_bn_training_mode(True)
        all_q_values = th.cat(self.critic(th.cat(all_obs), th.cat(all_actions)), dim=1)
        self.critic.set_bn_training_mode(False)
        sizes = [action.shape[0] for action in all_actions]
        current_q_values, next_q_values, *q_steps = th.split(all_q_values, sizes, dim=0)
        # (batch_size, n_critics) -> (n_critics, batch_size, 1)
        current_q_values = current_q_values.T[..., None]

        with th.no_grad():
            # Compute the target Q value: min over the critics, add entropy term
            next_q_values = th.min(next_q_values.detach(), dim=1).values - ent_coef * next_log_prob
            q_taken = th.min(q_steps[0].detach(), dim=1).values if q_steps else None
            # the operator's returns: r + gamma (1 - done) V on one-step segments, its recursion on longer ones
            result = plan.complete(data, next_q_values, q_taken)
        return current_q_values, result

    @th.no_grad()
    def _multistep_target(self, data: SequenceSamples, ent_coef: th.Tensor) -> TraceResult:
        """
        The targets :meth:`train` would regress on for ``data`` (:meth:`_critic_pass`), without changing the model: the
        running statistics of the critics' batch renormalisation are put back after the pass.
        """
        saved = [buffer.clone() for buffer in self.critic.buffers()]
        try:
            return self._critic_pass(data, ent_coef)[1]
        finally:
            for buffer, value in zip(self.critic.buffers(), saved, strict=True):
                buffer.copy_(value)
