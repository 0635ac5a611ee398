"""TQC (sb3-contrib) with multi-step targets from a trace operator (T4 by default)."""

from __future__ import annotations

import numpy as np
import torch as th
from sb3_contrib import TQC
from sb3_contrib.common.utils import quantile_huber_loss
from sb3_contrib.tqc.policies import TQCPolicy
from stable_baselines3.common.utils import polyak_update

from sb3_t4.algorithms.continuous import SoftActorMixin
from sb3_t4.algorithms.rows import with_steps
from sb3_t4.buffers import SequenceSamples
from sb3_t4.operators import TraceResult

__all__ = ["TQCMultiStep"]


class TQCMultiStep(SoftActorMixin, TQC):
    """
    Truncated Quantile Critics (Kuznetsov et al., 2020, "Controlling Overestimation Bias with Truncated Mixture of
    Continuous Distributional Quantile Critics"; sb3-contrib's ``TQC``) whose critic target is a multi-step trace
    operator over segments of replayed experience: T4 (Time To Truncate Trajectory, "Stochastic Truncation for
    Multi-Step Off-Policy RL"), Retrace, Peng's Q(lambda), uncorrected n-step or one-step.

    The operator is applied atom by atom, as :class:`~sb3_t4.QRDQNMultiStep` applies it quantile by quantile: at every
    state ``s`` it reads, ``V(s)`` is TQC's vector of target atoms, the quantiles of all target critics at
    ``(s, a~)`` (``a~`` a fresh sample of the current actor) pooled, sorted, the top
    ``top_quantiles_to_drop_per_net * n_critics`` dropped, minus ``alpha log pi(a~ | s)``; ``Qbar(s_j, a_j)``, which
    Retrace and T4 read, is the same sorted, truncated atoms at the stored action. Atom ``k`` of a target is the
    operator's return of the atoms ``k``. With ``operator="one_step"`` this is exactly TQC's target, with
    ``operator="nstep", cap_length=n`` exactly TQC's ``n_steps=n`` target. Everything else is TQC: the quantile Huber
    loss of every critic's quantiles against all target atoms at ``(s_0, a_0)``, the actor and the entropy
    coefficient updated at ``s_0``, the target critics by Polyak averaging.

    The traces, and T4's disagreement and truncation point, depend on the policies only, as for
    :class:`~sb3_t4.SACMultiStep` (TQC's actor is SAC's squashed Gaussian): ``log_pi`` is the current actor's
    log-density of the stored action, ``log beta`` the density recorded when the action was chosen. They are drawn
    once per segment and shared by its atoms. Retrace or T4 atom by atom is a heuristic: the corrections are derived
    for expected values, not for distributions. gSDE and extra action noise make the behaviour density unknown; they
    are refused for the operators that read it.

    :param operator: Name of a registered operator (``"t4"``, ``"retrace"``, ``"pql"``, ``"nstep"``, ``"one_step"``
        or a user-registered one) or a :class:`~sb3_t4.operators.TraceOperator` instance whose ``gamma`` equals
        ``gamma``
    :param cap_length: ``K``, the maximum segment length (default 5, the paper's Table 3)
    :param lambda_: Trace decay in [0, 1] (default 0.7, the paper's Table 3; ignored by ``one_step`` and ``nstep``)
    :param operator_kwargs: The operator's own options (T4: ``dict(disagreement="paper")``, the default, or
        ``dict(disagreement="coupling")``); ``disagreement=`` itself, sb3_t4 0.1.0's argument, is deprecated
    :param chunk_length: ``C``, sequence sampling (default 1, independent segments): a batch is drawn as chunks of
        ``C`` consecutive starts and the target inputs are evaluated once per stored step (docs/operators.md,
        section 1)

    The remaining parameters are TQC's, unchanged (see :class:`sb3_contrib.TQC`), except ``n_steps``, which must
    stay 1 (use ``operator="nstep"`` instead), and ``replay_buffer_class``, which must be a
    :class:`~sb3_t4.SequenceReplayBuffer`.
    """

    policy: TQCPolicy
    _default_tb_log_name = "TQCMultiStep"

    @property
    def n_target_atoms(self) -> int:
        """``N``, the atoms of a target: every critic's quantiles less the ``top_quantiles_to_drop_per_net`` of each."""
        return self.critic.quantiles_total - self.top_quantiles_to_drop_per_net * self.critic.n_critics

    def train(self, gradient_steps: int, batch_size: int = 64) -> None:
        """As :meth:`sb3_contrib.TQC.train`, except the target atoms come from :meth:`_multistep_target`."""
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
                # (TQC's automatic target entropy is a NumPy float32, an explicit one a float)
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
                target_quantiles = result.targets.unsqueeze(dim=1)  # [B, 1, N]: every critic against all atoms
            self._accumulate_trace_stats(result, replay_data.mask)

            current_quantiles = self.critic(observations, actions)  # [B, n_critics, n_quantiles]
            critic_loss = quantile_huber_loss(current_quantiles, target_quantiles, sum_over_quantiles=False)
            critic_losses.append(critic_loss.item())

            self.critic.optimizer.zero_grad()
            critic_loss.backward()
            self.critic.optimizer.step()

            qf_pi = self.critic(observations, actions_pi).mean(dim=2).mean(dim=1, keepdim=True)
            actor_loss = (ent_coef * log_prob - qf_pi).mean()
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
        sb3-contrib's TQC target atoms, ``r + gamma (1 - done) (atoms(s', a~) - alpha log pi(a~ | s'))`` with
        ``a~ ~ pi(. | s')`` of the current actor and ``atoms`` the target critics' quantiles pooled, sorted and
        truncated, for every value the operator reads (docs/operators.md, section 2): the atoms of ``V(s_{i+1})`` at the
        bootstrap rows and of ``Qbar(s_j, a_j)`` at the steps the traces reach, and ``log pi(a_j | s_j)`` for the traces.

        :param data: ``[B, K]`` segments from the buffer
        :param ent_coef: ``alpha``
        :return: the operator's result; ``targets`` is ``[B, N]``, ``N`` = :attr:`n_target_atoms`
        """
        rows = self._segment_rows(data)  # the valid rows: one per stored step with chunks
        # The target policy pi at s_1 .. s_{L-1} (operators that read it): the current actor's log pi(a_j | s_j)
        policy, log_pi = self._target_policy(rows, data)
        plan = self._plan_rows(rows, data, log_pi)  # the bootstrap rows and the steps those traces reach
        bootstrap = rows.select(plan.v_index, every_row=plan.v_every_row)
        next_observations = bootstrap.take(data.next_observations)
        # Select action according to policy: a~ at s_{i+1} of the bootstrap rows
        next_actions, next_log_prob = self._bootstrap_actions(policy, rows, bootstrap, next_observations)
        # Compute and cut quantiles at the next state, with the atoms of Qbar(s_j, a_j) at the steps in the same pass
        observations, actions, steps = with_steps(rows, plan, data, next_observations, next_actions)
        quantiles = self.critic_target(observations, actions)  # [n, n_critics, n_quantiles]
        # Sort and drop top k quantiles to control overestimation
        atoms, _ = th.sort(quantiles.reshape(quantiles.shape[0], -1))
        atoms = atoms[:, : self.n_target_atoms]  # [n, N]
        # add entropy term (the same number off every atom)
        next_atoms = atoms[: next_actions.shape[0]] - ent_coef * next_log_prob.reshape(-1, 1)
        q_taken = None if steps is None else steps.back(atoms[next_actions.shape[0] :])
        # the operator's returns, atom by atom: r + gamma (1 - done) V on one-step segments, its recursion on longer ones
        return plan.complete(data, bootstrap.back(next_atoms), q_taken)
