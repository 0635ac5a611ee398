"""QR-DQN (sb3-contrib) with multi-step targets from a trace operator (T4 by default)."""

from __future__ import annotations

import math

import numpy as np
import torch as th
from sb3_contrib import QRDQN
from sb3_contrib.common.utils import quantile_huber_loss
from sb3_contrib.qrdqn.policies import QRDQNPolicy

from sb3_t4.algorithms.discrete import DiscreteMultiStepMixin
from sb3_t4.algorithms.rows import take_rows
from sb3_t4.buffers import SequenceSamples
from sb3_t4.operators import TraceResult

__all__ = ["QRDQNMultiStep"]


class QRDQNMultiStep(DiscreteMultiStepMixin, QRDQN):
    """
    Quantile-regression DQN (Dabney et al., 2018; sb3-contrib's ``QRDQN``) whose target is
    a multi-step trace operator over segments of replayed experience: T4 (Time To Truncate
    Trajectory, "Stochastic Truncation for Multi-Step Off-Policy RL"), Retrace, Peng's
    Q(lambda), uncorrected n-step or one-step. The paper's Atari experiments use a
    distributional learner (C51) with T4; QR-DQN is the distributional backbone of the
    SB3 ecosystem.

    The operator is applied to every quantile's target, quantiles treated as extra batch
    entries: ``V`` is the quantile of the target network at the greedy action (greedy for
    the mean over quantiles) and ``q_taken`` the quantile at the stored action. The traces,
    and for T4 its Bernoulli draws and truncation point, are computed once per segment and
    shared by all its quantiles. Applying Retrace or T4 quantile by quantile is a heuristic:
    the corrections are derived for expected values, not for distributions.

    Behaviour and target policies are as in :class:`~sb3_t4.DQNMultiStep` (epsilon-greedy;
    greedy with respect to the target network, ``log pi`` 0 or ``-inf``).

    :param operator: Name of a registered operator or a :class:`~sb3_t4.operators.TraceOperator`
    :param cap_length: ``K``, the maximum segment length (default 5)
    :param lambda_: Trace decay in [0, 1] (default 0.7; the paper's Atari runs use 1)
    :param operator_kwargs: The operator's own options (T4: ``dict(disagreement="paper")``, the default, or
        ``dict(disagreement="coupling")``); ``disagreement=`` itself, sb3_t4 0.1.0's argument, is deprecated
    :param chunk_length: ``C``, sequence sampling (default 1, independent segments): a batch is drawn as chunks of
        ``C`` consecutive starts and the target inputs are evaluated once per stored step (docs/operators.md,
        section 1)

    The remaining parameters are QR-DQN's, unchanged (see :class:`sb3_contrib.QRDQN`),
    except ``n_steps``, which must stay 1, and ``replay_buffer_class``, which must be a
    :class:`~sb3_t4.SequenceReplayBuffer`.
    """

    policy: QRDQNPolicy
    _default_tb_log_name = "QRDQNMultiStep"

    def _online_greedy(self, observations: th.Tensor) -> th.Tensor:
        return self.quantile_net(observations).mean(dim=1).argmax(dim=1)

    def train(self, gradient_steps: int, batch_size: int = 100) -> None:
        """As :meth:`sb3_contrib.QRDQN.train`, except the target quantiles come from :meth:`_multistep_target`."""
        self.policy.set_training_mode(True)
        self._update_learning_rate(self.policy.optimizer)

        losses = []
        for _ in range(gradient_steps):
            replay_data = self._sample_segments(batch_size)

            with th.no_grad():
                result = self._multistep_target(replay_data)
                target_quantiles = result.targets  # [B, N]
            self._accumulate_trace_stats(result, replay_data.mask)

            # Get current quantile estimates at (s_0, a_0) of each segment
            current_quantiles = self.quantile_net(replay_data.observations[:, 0])  # [B, N, A]
            # Make "n_quantiles" copies of actions, and reshape to (batch_size, n_quantiles, 1).
            actions = replay_data.actions[:, 0, :, None].long().expand(target_quantiles.shape[0], self.n_quantiles, 1)
            # Retrieve the quantiles for the actions from the replay buffer
            current_quantiles = th.gather(current_quantiles, dim=2, index=actions).squeeze(dim=2)

            # Compute Quantile Huber loss, summing over a quantile dimension as in the paper.
            loss = quantile_huber_loss(current_quantiles, target_quantiles, sum_over_quantiles=True)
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
        sb3-contrib's QR-DQN target quantiles, ``r + gamma (1 - done) theta(s', a*)`` with ``a*`` greedy for the mean
        of the target network's quantiles ``theta``, quantile by quantile for every value the operator reads
        (docs/operators.md, section 2): ``V(s_{i+1})`` at the bootstrap rows, ``Qbar(s_j, a_j)`` (the quantiles at the
        stored action) at the steps the traces reach and, for the traces, ``log pi(a_j | s_j)`` of the greedy policy (0
        at its greedy action, ``-inf`` elsewhere).

        :param data: ``[B, K]`` segments from the buffer
        :return: the operator's result; ``targets`` is ``[B, N]``, ``N`` = ``n_quantiles``
        """
        op = self.trace_operator
        rows = self._segment_rows(data)  # the valid rows: one per stored step with chunks
        # Operators that read pi or Qbar(s_j, a_j): one target-network pass over the valid rows (s_j is s_{i+1} of row
        # j - 1), which gives pi, V and Qbar alike
        quantiles, greedy, log_pi = None, None, None
        if op.reads_target_policy or "q_taken" in op.reads:
            quantiles = self.quantile_net_target(rows.valid_rows.take(data.next_observations))  # [n_valid, N, A]
            greedy = quantiles.mean(dim=1).argmax(dim=1)  # [n_valid]
            if op.reads_target_policy:  # greedy for the target network: log pi(a_{i+1} | s_{i+1}) is 0 or -inf
                successors = rows.successors(data.actions).reshape(-1).long()  # a_{i+1} beside s_{i+1}
                log_pi = rows.to_steps(th.where(successors == greedy, 0.0, -math.inf))
        plan = self._plan_rows(rows, data, log_pi)  # the bootstrap rows and the steps those traces reach
        if quantiles is None or greedy is None:
            # Compute the quantiles of next observation, at the bootstrap rows only
            bootstrap = rows.select(plan.v_index, every_row=plan.v_every_row)
            next_quantiles = self.quantile_net_target(bootstrap.take(data.next_observations))
            # Follow greedy policy: the actions which maximize the next Q values, every quantile
            next_greedy = next_quantiles.mean(dim=1).argmax(dim=1)
            return plan.complete(data, bootstrap.back(_at_actions(next_quantiles, next_greedy)))
        keep = rows.position(plan.v_index)
        next_quantiles = _at_actions(quantiles[keep], greedy[keep])
        q_taken = None
        if plan.q_index is not None:  # Qbar(s_j, a_j): the stored action's quantiles at s_j, row j - 1's s_{i+1}
            taken = take_rows(data.actions, plan.q_index).reshape(-1).long()
            q_taken = _at_actions(quantiles[rows.position(plan.q_index - 1)], taken)
        return plan.complete(data, next_quantiles, q_taken)


def _at_actions(quantiles: th.Tensor, actions: th.Tensor) -> th.Tensor:
    """``quantiles[n, :, actions[n]]``: ``[n, N, A]`` and ``[n]`` to ``[n, N]``."""
    index = actions[:, None, None].expand(quantiles.shape[0], quantiles.shape[1], 1)
    return quantiles.gather(dim=2, index=index).squeeze(dim=2)
