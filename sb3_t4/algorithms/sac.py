"""SAC with multi-step targets from a trace operator (T4 by default)."""

from __future__ import annotations

from typing import Any

import numpy as np
import torch as th
from stable_baselines3 import SAC
from stable_baselines3.common.noise import ActionNoise
from stable_baselines3.common.utils import polyak_update
from stable_baselines3.sac.policies import SACPolicy
from torch.nn import functional as F

from sb3_t4.algorithms.continuous import ContinuousMultiStepMixin
from sb3_t4.algorithms.rows import TargetBatch, TargetPolicy, take_rows
from sb3_t4.buffers import Observations
from sb3_t4.densities import squashed_gaussian_log_prob_np
from sb3_t4.operators import TraceOperator, operator_class

__all__ = ["SACMultiStep", "SoftActorMixin"]


class SoftActorMixin(ContinuousMultiStepMixin):
    """
    The part of :class:`SACMultiStep` and :class:`~sb3_t4.TQCMultiStep` that comes from their shared actor, SB3's
    squashed Gaussian with an entropy bonus: the refusals of the densities it cannot give, ``log beta`` of the executed
    action from the acting pass, ``log pi`` of the stored actions under the current actor and the bootstrap sample
    ``a~`` with its ``- alpha log pi(a~ | s)``. The backbone evaluates its target critic at ``a~``
    (:meth:`_target_values`) and keeps its own ``train``.
    """

    def _check_backbone_arguments(self, operator: str | TraceOperator, arguments: dict[str, Any]) -> None:
        if operator_class(operator).reads & {"log_mu", "log_pi"}:
            if arguments["use_sde"]:
                raise ValueError(
                    f"operator {operator_class(operator).name!r} reads policy densities, which gSDE's correlated "
                    "exploration does not provide; use use_sde=False or operator='nstep'/'pql'/'one_step'"
                )
            if arguments["action_noise"] is not None:
                raise ValueError(
                    f"operator {operator_class(operator).name!r} reads the behaviour density, which is unknown for "
                    f"{self._backbone.__name__} with extra action noise (a squashed Gaussian convolved with the noise); "
                    "use action_noise=None"
                )

    # ------------------------------------------------------------------ collection

    def _act_with_log_prob(
        self, action_noise: ActionNoise | None, noise: tuple[np.ndarray, np.ndarray] | None
    ) -> tuple[np.ndarray, np.ndarray]:
        # As SAC.predict: the squashed Gaussian's sample; log beta is its density at the stored (float32) action
        # (evaluated in numpy: the few values of one env step cost less there than the torch dispatch of the formula)
        self._evaluation_mode()
        with th.no_grad():
            mean, log_std, kwargs = self.actor.get_action_dist_params(self._observation_tensor())
            dist = self.actor.action_dist.proba_distribution(mean, log_std, **kwargs)
            buffer_action = self._scaled_policy_action(dist.get_actions(deterministic=False), action_noise)
        if self.use_sde or action_noise is not None:  # unknown density (refused for the operators that read it)
            return buffer_action, np.full(buffer_action.shape[0], np.nan, dtype=np.float32)
        log_prob = squashed_gaussian_log_prob_np(
            buffer_action.astype(np.float32), mean.cpu().numpy(), log_std.cpu().numpy(), self.actor.action_dist.epsilon
        )
        return buffer_action, log_prob.astype(np.float32)

    # ------------------------------------------------------------------ training

    def _target_policy(self, batch: TargetBatch) -> TargetPolicy:
        """
        ``log pi(a_{i+1} | s_{i+1})`` under the current actor, from one actor pass over the valid rows; the
        distribution is kept, so that the bootstrap samples ``a~`` of :meth:`_bootstrap_actions` come from it.
        """
        data, rows = batch.data, batch.rows
        observations = take_rows(data.next_observations, rows.valid, every_row=rows.valid_every_row)
        mean, log_std, _ = self.actor.get_action_dist_params(observations)
        dist = self.actor.action_dist.proba_distribution(mean, log_std)
        return TargetPolicy(dist.log_prob(rows.successors(data.actions)), dist)

    def _bootstrap_actions(
        self, batch: TargetBatch, v_index: th.Tensor, next_observations: Observations
    ) -> tuple[th.Tensor, th.Tensor | None]:
        """
        ``a~ ~ pi(. | s_{i+1})`` of the current actor and ``- alpha log pi(a~ | s_{i+1})``: the soft value of SB3's SAC
        target, ``V(s) = min_k Qbar_k(s, a~) - alpha log pi(a~ | s)`` (TQC's: its truncated atoms at ``(s, a~)``, minus
        the same term). Drawn from :meth:`_target_policy`'s distribution when there is one (one draw per valid row, kept
        at the bootstrap rows), from an actor pass at the bootstrap rows otherwise (with gSDE, its latent features).
        """
        if batch.policy is None:
            mean, log_std, dist_kwargs = self.actor.get_action_dist_params(next_observations)
            next_actions, next_log_prob = self.actor.action_dist.log_prob_from_params(mean, log_std, **dist_kwargs)
        else:
            dist = batch.policy.state
            keep = batch.rows.position(v_index)
            all_actions = dist.sample()
            all_log_prob = dist.log_prob(all_actions, dist.gaussian_actions)
            next_actions, next_log_prob = all_actions[keep], all_log_prob[keep]
        assert batch.ent_coef is not None, "the soft value needs the entropy coefficient"
        return next_actions, -(batch.ent_coef * next_log_prob)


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
