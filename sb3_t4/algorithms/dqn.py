"""DQN with multi-step targets from a trace operator (T4 by default)."""

from __future__ import annotations

import math

import numpy as np
import torch as th
from stable_baselines3 import DQN
from stable_baselines3.dqn.policies import DQNPolicy
from torch.nn import functional as F

from sb3_t4.algorithms.discrete import DiscreteMultiStepMixin
from sb3_t4.algorithms.rows import take_rows
from sb3_t4.buffers import SequenceSamples
from sb3_t4.operators import TraceResult

__all__ = ["DQNMultiStep"]


class DQNMultiStep(DiscreteMultiStepMixin, DQN):
    """
    Deep Q-Network whose target is a multi-step trace operator over segments of replayed
    experience: T4 (Time To Truncate Trajectory, "Stochastic Truncation for Multi-Step
    Off-Policy RL"), Retrace, Peng's Q(lambda), uncorrected n-step or one-step.

    Everything else is DQN (Mnih et al., 2015) as in Stable-Baselines3 (Huber loss at
    ``(s_0, a_0)``, gradient clipping, periodic target updates).

    - Behaviour ``beta``: epsilon-greedy, ``eps / |A| + (1 - eps)`` on the greedy action of
      the online network and ``eps / |A|`` elsewhere, with the schedule's current ``eps``
      (``1 / |A|`` during warm-up).
    - Target ``pi``: greedy with respect to the target network, so that
      ``V(s) = max_a Qbar(s, a)``; ``log pi`` is 0 on the greedy action and ``-inf``
      elsewhere. Retrace's traces are then ``lambda`` on greedy actions and 0 otherwise
      (Watkins-like cutting); both T4 proxies are dimension-free here, and the coupling
      one is an unbiased estimate of the action-level TV distance.

    :param operator: Name of a registered operator or a :class:`~sb3_t4.operators.TraceOperator`
    :param cap_length: ``K``, the maximum segment length (default 5)
    :param lambda_: Trace decay in [0, 1] (default 0.7; the paper's Atari runs use 1)
    :param operator_kwargs: The operator's own options (T4: ``dict(disagreement="paper")``, the default, or
        ``dict(disagreement="coupling")``); ``disagreement=`` itself, sb3_t4 0.1.0's argument, is deprecated
    :param chunk_length: ``C``, sequence sampling (default 1, independent segments): a batch is drawn as chunks of
        ``C`` consecutive starts and the target inputs are evaluated once per stored step (docs/operators.md,
        section 1)

    The remaining parameters are DQN's, unchanged (see :class:`stable_baselines3.DQN`),
    except ``n_steps``, which must stay 1, and ``replay_buffer_class``, which must be a
    :class:`~sb3_t4.SequenceReplayBuffer`.
    """

    policy: DQNPolicy
    _default_tb_log_name = "DQNMultiStep"

    def _online_greedy(self, observations: th.Tensor) -> th.Tensor:
        return self.q_net(observations).argmax(dim=1)

    def train(self, gradient_steps: int, batch_size: int = 100) -> None:
        """As :meth:`stable_baselines3.DQN.train`, except the target comes from :meth:`_multistep_target`."""
        self.policy.set_training_mode(True)
        self._update_learning_rate(self.policy.optimizer)

        losses = []
        for _ in range(gradient_steps):
            replay_data = self._sample_segments(batch_size)

            with th.no_grad():
                result = self._multistep_target(replay_data)
                target_q_values = result.targets.reshape(-1, 1)
            self._accumulate_trace_stats(result, replay_data.mask)

            # Get current Q-values estimates at (s_0, a_0) of each segment
            current_q_values = self.q_net(replay_data.observations[:, 0])
            current_q_values = th.gather(current_q_values, dim=1, index=replay_data.actions[:, 0].long())

            # Compute Huber loss (less sensitive to outliers)
            loss = F.smooth_l1_loss(current_q_values, target_q_values)
            losses.append(loss.item())

            self.policy.optimizer.zero_grad()
            loss.backward()
            if self.max_grad_norm is not None:
                th.nn.utils.clip_grad_norm_(self.policy.parameters(), self.max_grad_norm)
            self.policy.optimizer.step()

        self._n_updates += gradient_steps

        self.logger.record("train/n_updates", self._n_updates, exclude="tensorboard")
        self.logger.record("train/loss", np.mean(losses))
        self._record_trace_stats()

    @th.no_grad()
    def _multistep_target(self, data: SequenceSamples) -> TraceResult:
        """
        SB3's DQN target, ``r + gamma (1 - done) max_a Qbar(s', a)``, for every value the operator reads
        (docs/operators.md, section 2): ``V(s_{i+1})`` at the bootstrap rows, ``Qbar(s_j, a_j)`` at the steps the
        traces reach and, for the traces, ``log pi(a_j | s_j)`` of the greedy policy of the target network (0 at its
        greedy action, ``-inf`` elsewhere).

        :param data: ``[B, K]`` segments from the buffer
        :return: the operator's result; ``targets`` is ``[B]``
        """
        op = self.trace_operator
        rows = self._segment_rows(data)  # the valid rows: one per stored step with chunks
        # Operators that read pi or Qbar(s_j, a_j): one target-network pass over the valid rows (s_j is s_{i+1} of row
        # j - 1), which gives pi, V and Qbar alike
        values, log_pi = None, None
        if op.reads_target_policy or "q_taken" in op.reads:
            values = self.q_net_target(rows.valid_rows.take(data.next_observations))  # [n_valid, A]
            if op.reads_target_policy:  # greedy for the target network: log pi(a_{i+1} | s_{i+1}) is 0 or -inf
                successors = rows.successors(data.actions).reshape(-1).long()  # a_{i+1} beside s_{i+1}
                log_pi = rows.to_steps(th.where(successors == values.argmax(dim=1), 0.0, -math.inf))
        plan = self._plan_rows(rows, data, log_pi)  # the bootstrap rows and the steps those traces reach
        if values is None:
            # Compute the next Q-values using the target network, at the bootstrap rows only
            bootstrap = rows.select(plan.v_index, every_row=plan.v_every_row)
            next_q_values = self.q_net_target(bootstrap.take(data.next_observations))
            # Follow greedy policy: use the one with the highest value
            return plan.complete(data, bootstrap.back(next_q_values.max(dim=1).values))
        next_q_values = values[rows.position(plan.v_index)].max(dim=1).values
        q_taken = None
        if plan.q_index is not None:  # Qbar(s_j, a_j): the stored action's value at s_j, row j - 1's s_{i+1}
            taken = take_rows(data.actions, plan.q_index).long()  # [n_q, 1]
            q_taken = th.gather(values[rows.position(plan.q_index - 1)], dim=1, index=taken).squeeze(dim=1)
        return plan.complete(data, next_q_values, q_taken)
