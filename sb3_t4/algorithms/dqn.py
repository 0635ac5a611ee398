"""DQN with multi-step targets from a trace operator (T4 by default)."""

from __future__ import annotations

import torch as th
from stable_baselines3 import DQN
from stable_baselines3.dqn.policies import DQNPolicy
from torch.nn import functional as F

from sb3_t4.algorithms.discrete import DiscreteMultiStepMixin
from sb3_t4.buffers import SequenceSamples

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

    def _target_values_at(self, observations: th.Tensor) -> th.Tensor:
        return self.q_net_target(observations)[:, None, :]

    def _online_greedy(self, observations: th.Tensor) -> th.Tensor:
        return self.q_net(observations).argmax(dim=1)

    def _loss(self, data: SequenceSamples, targets: th.Tensor) -> th.Tensor:
        """DQN's Huber loss at ``(s_0, a_0)`` against the targets ``[B, 1]``."""
        current = th.gather(self.q_net(data.observations[:, 0]), dim=1, index=data.actions[:, 0].long())
        return F.smooth_l1_loss(current, targets)
