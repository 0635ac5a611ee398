"""QR-DQN (sb3-contrib) with multi-step targets from a trace operator (T4 by default)."""

from __future__ import annotations

import torch as th
from sb3_contrib import QRDQN
from sb3_contrib.common.utils import quantile_huber_loss
from sb3_contrib.qrdqn.policies import QRDQNPolicy

from sb3_t4.algorithms.discrete import DiscreteMultiStepMixin
from sb3_t4.buffers import SequenceSamples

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

    def _target_values_at(self, observations: th.Tensor) -> th.Tensor:
        return self.quantile_net_target(observations)

    def _online_greedy(self, observations: th.Tensor) -> th.Tensor:
        return self.quantile_net(observations).mean(dim=1).argmax(dim=1)

    def _loss(self, data: SequenceSamples, targets: th.Tensor) -> th.Tensor:
        """QR-DQN's quantile Huber loss at ``(s_0, a_0)`` against the target quantiles ``[B, N]``."""
        current = self.quantile_net(data.observations[:, 0])  # [B, N, A]
        actions = data.actions[:, 0, :, None].long().expand(targets.shape[0], self.n_quantiles, 1)
        current = th.gather(current, dim=2, index=actions).squeeze(dim=2)
        return quantile_huber_loss(current, targets, sum_over_quantiles=True)
