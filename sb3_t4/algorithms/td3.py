"""TD3 with multi-step targets from a trace operator (T4 by default)."""

from __future__ import annotations

from typing import Any

import numpy as np
import torch as th
from stable_baselines3 import TD3
from stable_baselines3.common.noise import ActionNoise
from stable_baselines3.common.utils import polyak_update
from stable_baselines3.td3.policies import TD3Policy
from torch.nn import functional as F

from sb3_t4.algorithms.continuous import ContinuousMultiStepMixin, check_behaviour_noise
from sb3_t4.algorithms.rows import with_steps
from sb3_t4.buffers import SequenceSamples
from sb3_t4.densities import clipped_gaussian_log_prob, clipped_gaussian_log_prob_np
from sb3_t4.operators import TraceOperator, TraceResult, operator_class

__all__ = ["TD3MultiStep"]


class TD3MultiStep(ContinuousMultiStepMixin, TD3):
    """
    Twin Delayed DDPG whose critic target is a multi-step trace operator over
    segments of replayed experience: T4 (Time To Truncate Trajectory, "Stochastic
    Truncation for Multi-Step Off-Policy RL"), Retrace, Peng's Q(lambda),
    uncorrected n-step or one-step.

    Everything else is TD3 (Fujimoto et al., 2018) as in Stable-Baselines3: clipped
    target-policy smoothing for the bootstrap values, delayed actor and target updates,
    the critic regressed and the actor updated at ``s_0`` of each segment.

    Densities (docs/operators.md section 2):

    - behaviour ``beta``: the actor's output at collection plus the exploration noise,
      clipped to the box (NormalActionNoise: its Gaussian; Ornstein-Uhlenbeck: the
      Gaussian of its next value given its current state; no noise: deterministic,
      ``log_mu = +inf``, so Retrace's traces are 0); a stored action at a bound
      carries the Gaussian mass beyond it;
    - target ``pi`` for the traces: the *target* actor's output with a Gaussian of
      width ``target_policy_noise``, clipped to the box. The smoothing noise's own clip
      at ``+-target_noise_clip`` is ignored in this density. ``target_policy_noise = 0``
      is refused for the operators that read ``log_pi``.

    :param operator: Name of a registered operator (``"t4"``, ``"retrace"``, ``"pql"``,
        ``"nstep"``, ``"one_step"`` or a user-registered one) or a
        :class:`~sb3_t4.operators.TraceOperator` instance whose ``gamma`` equals ``gamma``
    :param cap_length: ``K``, the maximum segment length (default 5, the paper's Table 2)
    :param lambda_: Trace decay in [0, 1] (default 0.7, the paper's Table 2; ignored by
        ``one_step`` and ``nstep``)
    :param operator_kwargs: The operator's own options (T4: ``dict(disagreement="paper")``, the default, or
        ``dict(disagreement="coupling")``); ``disagreement=`` itself, sb3_t4 0.1.0's argument, is deprecated
    :param chunk_length: ``C``, sequence sampling (default 1, independent segments): a batch is drawn as chunks of
        ``C`` consecutive starts and the target inputs are evaluated once per stored step (docs/operators.md,
        section 1)

    The remaining parameters are TD3's, unchanged (see :class:`stable_baselines3.TD3`),
    except ``n_steps``, which must stay 1 (use ``operator="nstep"`` instead), and
    ``replay_buffer_class``, which must be a :class:`~sb3_t4.SequenceReplayBuffer`.
    """

    policy: TD3Policy
    _default_tb_log_name = "TD3MultiStep"

    def _check_backbone_arguments(self, operator: str | TraceOperator, arguments: dict[str, Any]) -> None:
        check_behaviour_noise(operator, arguments["action_noise"])
        if "log_pi" in operator_class(operator).reads and not arguments["target_policy_noise"] > 0:
            raise ValueError(
                f"operator {operator_class(operator).name!r} reads log pi, the density of the target actor with "
                f"Gaussian smoothing of width target_policy_noise; it must be > 0, got {arguments['target_policy_noise']}"
            )

    # ------------------------------------------------------------------ collection

    def _act_with_log_prob(
        self, action_noise: ActionNoise | None, noise: tuple[np.ndarray, np.ndarray] | None
    ) -> tuple[np.ndarray, np.ndarray]:
        # As TD3.predict plus SB3's noise: the actor's output, then clip(mu + noise, -1, 1)
        self._evaluation_mode()
        with th.no_grad():
            mean = self.actor(self._observation_tensor())
        buffer_action = self._scaled_policy_action(mean, action_noise)
        n_envs = buffer_action.shape[0]
        if action_noise is None:  # deterministic behaviour: a Dirac, log_mu = +inf
            return buffer_action, np.full(n_envs, np.inf, dtype=np.float32)
        if noise is None:
            return buffer_action, np.full(n_envs, np.nan, dtype=np.float32)
        # (in numpy: the few values of one env step cost less there than the torch dispatch of the formula)
        centre = mean.cpu().numpy().astype(np.float64) + noise[0]
        return buffer_action, clipped_gaussian_log_prob_np(buffer_action, centre, noise[1]).astype(np.float32)

    # ------------------------------------------------------------------ training

    def train(self, gradient_steps: int, batch_size: int = 100) -> None:
        """As :meth:`stable_baselines3.TD3.train`, except the critic target comes from :meth:`_multistep_target`."""
        self.policy.set_training_mode(True)
        self._update_learning_rate([self.actor.optimizer, self.critic.optimizer])

        actor_losses, critic_losses = [], []
        for _ in range(gradient_steps):
            self._n_updates += 1
            replay_data = self._sample_segments(batch_size)
            observations, actions = replay_data.observations[:, 0], replay_data.actions[:, 0]

            with th.no_grad():
                result = self._multistep_target(replay_data)
                target_q_values = result.targets.reshape(-1, 1)
            self._accumulate_trace_stats(result, replay_data.mask)

            current_q_values = self.critic(observations, actions)
            critic_loss = sum(F.mse_loss(current_q, target_q_values) for current_q in current_q_values)
            assert isinstance(critic_loss, th.Tensor)
            critic_losses.append(critic_loss.item())

            self.critic.optimizer.zero_grad()
            critic_loss.backward()
            self.critic.optimizer.step()

            if self._n_updates % self.policy_delay == 0:
                actor_loss = -self.critic.q1_forward(observations, self.actor(observations)).mean()
                actor_losses.append(actor_loss.item())

                self.actor.optimizer.zero_grad()
                actor_loss.backward()
                self.actor.optimizer.step()

                polyak_update(self.critic.parameters(), self.critic_target.parameters(), self.tau)
                polyak_update(self.actor.parameters(), self.actor_target.parameters(), self.tau)
                polyak_update(self.critic_batch_norm_stats, self.critic_batch_norm_stats_target, 1.0)
                polyak_update(self.actor_batch_norm_stats, self.actor_batch_norm_stats_target, 1.0)

        self.logger.record("train/n_updates", self._n_updates, exclude="tensorboard")
        if len(actor_losses) > 0:
            self.logger.record("train/actor_loss", np.mean(actor_losses))
        self.logger.record("train/critic_loss", np.mean(critic_losses))
        self._record_trace_stats()

    @th.no_grad()
    def _multistep_target(self, data: SequenceSamples) -> TraceResult:
        """
        SB3's TD3 target, ``r + gamma (1 - done) min_k Qbar_k(s', clip(mubar(s') + clip(eps, -c, c), -1, 1))`` with
        ``eps ~ N(0, target_policy_noise^2)``, for every value the operator reads (docs/operators.md, section 2):
        ``V(s_{i+1})`` at the bootstrap rows, ``Qbar(s_j, a_j)`` at the steps the traces reach, and for the traces
        ``log pi(a_j | s_j)``, the clipped Gaussian ``N(mubar(s_j), target_policy_noise^2)`` at the stored action.

        :param data: ``[B, K]`` segments from the buffer
        :return: the operator's result; ``targets`` is ``[B]``
        """
        rows = self._segment_rows(data)  # the valid rows: one per stored step with chunks
        # The target policy pi at s_1 .. s_{L-1} (operators that read it): the target actor's smoothed density
        means, log_pi = None, None
        if self.trace_operator.reads_target_policy:
            means = self.actor_target(rows.valid_rows.take(data.next_observations))  # [n_valid, d]
            log_pi = rows.to_steps(clipped_gaussian_log_prob(rows.successors(data.actions), means, self.target_policy_noise))
        plan = self._plan_rows(rows, data, log_pi)  # the bootstrap rows and the steps those traces reach
        bootstrap = rows.select(plan.v_index, every_row=plan.v_every_row)
        next_observations = bootstrap.take(data.next_observations)
        # Select action according to policy and add clipped noise (the target actor's means of pi, where evaluated)
        if means is None:
            means = self.actor_target(next_observations)
        else:
            means = means[rows.position(bootstrap.flat)]
        noise = th.empty_like(means).normal_(0, self.target_policy_noise)
        noise = noise.clamp(-self.target_noise_clip, self.target_noise_clip)
        next_actions = (means + noise).clamp(-1, 1)
        # Compute the next Q-values: min over all critics targets, with Qbar(s_j, a_j) at the steps in the same pass
        observations, actions, steps = with_steps(rows, plan, data, next_observations, next_actions)
        q_values = th.min(th.cat(self.critic_target(observations, actions), dim=1), dim=1).values
        next_q_values = q_values[: next_actions.shape[0]]
        q_taken = None if steps is None else steps.back(q_values[next_actions.shape[0] :])
        # the operator's returns: r + gamma (1 - done) V on one-step segments, its recursion on longer ones
        return plan.complete(data, bootstrap.back(next_q_values), q_taken)
