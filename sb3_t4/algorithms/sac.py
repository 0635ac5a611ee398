"""SAC with multi-step targets from a trace operator (T4 by default)."""

from __future__ import annotations

import numpy as np
import torch as th
from stable_baselines3 import SAC
from stable_baselines3.common.utils import polyak_update
from stable_baselines3.sac.policies import SACPolicy
from torch.nn import functional as F

from sb3_t4.algorithms.continuous import SoftActorMixin
from sb3_t4.algorithms.rows import with_steps
from sb3_t4.buffers import SequenceSamples
from sb3_t4.operators import TraceResult

__all__ = ["SACMultiStep"]


class SACMultiStep(SoftActorMixin, SAC):
    """
    Soft Actor-Critic whose critic target is a multi-step trace operator over
    segments of replayed experience: T4 (Time To Truncate Trajectory, "Stochastic
    Truncation for Multi-Step Off-Policy RL"), Retrace, Peng's Q(lambda),
    uncorrected n-step or one-step.

    Everything else is SAC (Haarnoja et al., 2018) as in Stable-Baselines3: the
    critic is regressed at ``(s_0, a_0)`` of each segment, the actor and the entropy
    coefficient are updated at ``s_0`` only, and the target networks by Polyak averaging.

    The target policy ``pi`` of the traces is the current actor: ``log_pi`` is SB3's
    squashed-Gaussian log-density of the stored action (inverse tanh), the same
    formula as the behaviour log-probability recorded at collection. Warm-up
    actions are uniform on the box (``-d log 2``). gSDE and extra action noise
    make the behaviour density unknown; they are refused for the operators that read it.

    :param operator: Name of a registered operator (``"t4"``, ``"retrace"``, ``"pql"``,
        ``"nstep"``, ``"one_step"`` or a user-registered one) or a
        :class:`~sb3_t4.operators.TraceOperator` instance whose ``gamma`` equals ``gamma``
    :param cap_length: ``K``, the maximum segment length (default 5, the paper's Table 3)
    :param lambda_: Trace decay in [0, 1] (default 0.7, the paper's Table 3; ignored by
        ``one_step`` and ``nstep``)
    :param operator_kwargs: The operator's own options (T4: ``dict(disagreement="paper")``, the default, or
        ``dict(disagreement="coupling")``); ``disagreement=`` itself, sb3_t4 0.1.0's argument, is deprecated
    :param chunk_length: ``C``, sequence sampling (default 1, independent segments): a batch is drawn as chunks of
        ``C`` consecutive starts and the target inputs are evaluated once per stored step (docs/operators.md,
        section 1)

    The remaining parameters are SAC's, unchanged (see :class:`stable_baselines3.SAC`),
    except ``n_steps``, which must stay 1 (use ``operator="nstep"`` instead), and
    ``replay_buffer_class``, which must be a :class:`~sb3_t4.SequenceReplayBuffer`.
    """

    policy: SACPolicy
    _default_tb_log_name = "SACMultiStep"

    def train(self, gradient_steps: int, batch_size: int = 64) -> None:
        """As :meth:`stable_baselines3.SAC.train`, except the critic target comes from :meth:`_multistep_target`."""
        self.policy.set_training_mode(True)
        optimizers = [self.actor.optimizer, self.critic.optimizer]
        if self.ent_coef_optimizer is not None:
            optimizers += [self.ent_coef_optimizer]
        self._update_learning_rate(optimizers)

        ent_coef_losses, ent_coefs = [], []
        actor_losses, critic_losses = [], []

        for gradient_step in range(gradient_steps):
            replay_data = self._sample_segments(batch_size)
            observations, actions = replay_data.observations[:, 0], replay_data.actions[:, 0]

            if self.use_sde:
                self.actor.reset_noise()

            actions_pi, log_prob = self.actor.action_log_prob(observations)
            log_prob = log_prob.reshape(-1, 1)

            ent_coef_loss = None
            if self.ent_coef_optimizer is not None and self.log_ent_coef is not None:
                ent_coef = th.exp(self.log_ent_coef.detach())
                assert isinstance(self.target_entropy, float)
                ent_coef_loss = -(self.log_ent_coef * (log_prob + self.target_entropy).detach()).mean()
                ent_coef_losses.append(ent_coef_loss.item())
            else:
                ent_coef = self.ent_coef_tensor
            ent_coefs.append(ent_coef.item())

            if ent_coef_loss is not None and self.ent_coef_optimizer is not None:
                self.ent_coef_optimizer.zero_grad()
                ent_coef_loss.backward()
                self.ent_coef_optimizer.step()

            with th.no_grad():
                result = self._multistep_target(replay_data, ent_coef)
                target_q_values = result.targets.reshape(-1, 1)
            self._accumulate_trace_stats(result, replay_data.mask)

            current_q_values = self.critic(observations, actions)
            critic_loss = 0.5 * sum(F.mse_loss(current_q, target_q_values) for current_q in current_q_values)
            assert isinstance(critic_loss, th.Tensor)
            critic_losses.append(critic_loss.item())

            self.critic.optimizer.zero_grad()
            critic_loss.backward()
            self.critic.optimizer.step()

            q_values_pi = th.cat(self.critic(observations, actions_pi), dim=1)
            min_qf_pi, _ = th.min(q_values_pi, dim=1, keepdim=True)
            actor_loss = (ent_coef * log_prob - min_qf_pi).mean()
            actor_losses.append(actor_loss.item())

            self.actor.optimizer.zero_grad()
            actor_loss.backward()
            self.actor.optimizer.step()

            if gradient_step % self.target_update_interval == 0:
                polyak_update(self.critic.parameters(), self.critic_target.parameters(), self.tau)
                polyak_update(self.batch_norm_stats, self.batch_norm_stats_target, 1.0)

        self._n_updates += gradient_steps

        self.logger.record("train/n_updates", self._n_updates, exclude="tensorboard")
        self.logger.record("train/ent_coef", np.mean(ent_coefs))
        self.logger.record("train/actor_loss", np.mean(actor_losses))
        self.logger.record("train/critic_loss", np.mean(critic_losses))
        if len(ent_coef_losses) > 0:
            self.logger.record("train/ent_coef_loss", np.mean(ent_coef_losses))
        self._record_trace_stats()

    @th.no_grad()
    def _multistep_target(self, data: SequenceSamples, ent_coef: th.Tensor) -> TraceResult:
        """
        SB3's SAC target, ``r + gamma (1 - done) (min_k Qbar_k(s', a~) - alpha log pi(a~ | s'))`` with ``a~ ~ pi(. | s')``
        of the current actor, for every value the operator reads (docs/operators.md, section 2): ``V(s_{i+1})`` at the
        bootstrap rows, ``Qbar(s_j, a_j)`` at the steps the traces reach, and ``log pi(a_j | s_j)`` for the traces.

        :param data: ``[B, K]`` segments from the buffer
        :param ent_coef: ``alpha``
        :return: the operator's result; ``targets`` is ``[B]``
        """
        rows = self._segment_rows(data)  # the valid rows: one per stored step with chunks
        # The target policy pi at s_1 .. s_{L-1} (operators that read it): the current actor's log pi(a_j | s_j)
        policy, log_pi = self._target_policy(rows, data)
        plan = self._plan_rows(rows, data, log_pi)  # the bootstrap rows and the steps those traces reach
        bootstrap = rows.select(plan.v_index, every_row=plan.v_every_row)
        next_observations = bootstrap.take(data.next_observations)
        # Select action according to policy: a~ at s_{i+1} of the bootstrap rows
        next_actions, next_log_prob = self._bootstrap_actions(policy, rows, bootstrap, next_observations)
        # Compute the next Q values: min over all critics targets, with Qbar(s_j, a_j) at the steps in the same pass
        observations, actions, steps = with_steps(rows, plan, data, next_observations, next_actions)
        q_values = th.min(th.cat(self.critic_target(observations, actions), dim=1), dim=1).values
        # add entropy term
        next_q_values = q_values[: next_actions.shape[0]] - ent_coef * next_log_prob
        q_taken = None if steps is None else steps.back(q_values[next_actions.shape[0] :])
        # the operator's returns: r + gamma (1 - done) V on one-step segments, its recursion on longer ones
        return plan.complete(data, bootstrap.back(next_q_values), q_taken)
