"""The discrete-action part of the multi-step backbones DQN and QR-DQN: epsilon-greedy densities, greedy targets."""

from __future__ import annotations

import math
from abc import abstractmethod

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.noise import ActionNoise

from sb3_t4.algorithms.base import MultiStepMixin
from sb3_t4.algorithms.rows import TargetBatch, TargetPlan, TargetPolicy, take_rows
from sb3_t4.buffers import SequenceSamples

__all__ = ["DiscreteMultiStepMixin"]


class DiscreteMultiStepMixin(MultiStepMixin):
    """
    Shared by :class:`~sb3_t4.DQNMultiStep` and :class:`~sb3_t4.QRDQNMultiStep`.

    Behaviour: SB3's epsilon-greedy, so ``beta(a | s) = eps / |A| + (1 - eps) 1[a = argmax_a Q(s, a)]``
    with the schedule's current ``eps`` (uniform ``1 / |A|`` during warm-up).

    Target policy: greedy with respect to the target network, so that
    ``V(s) = max_a Qbar(s, a) = E_pi Qbar(s, .)`` and the operators keep ``Q^pi`` as their
    fixed point; ``log pi(a | s)`` is then 0 on the greedy action and ``-inf`` elsewhere.
    A backbone implements :meth:`_target_values_at` (``[n, N, |A|]``, ``N`` quantiles, 1 for
    DQN), :meth:`_online_greedy` and :meth:`_loss`.
    """

    # the backbone's (DQN's, QR-DQN's)
    action_space: spaces.Discrete
    max_grad_norm: float | None
    exploration_rate: float

    @abstractmethod
    def _target_values_at(self, observations: th.Tensor) -> th.Tensor:
        """Target-network values ``[n, N, |A|]`` (``N = 1`` for a scalar Q-network)."""

    @abstractmethod
    def _online_greedy(self, observations: th.Tensor) -> th.Tensor:
        """The greedy action ``[n]`` of the online network, as ``predict`` picks it."""

    @abstractmethod
    def _loss(self, data: SequenceSamples, targets: th.Tensor) -> th.Tensor:
        """The backbone's loss at ``(s_0, a_0)`` of each segment against its targets ``[B, N]`` (``N = 1`` for DQN)."""

    def train(self, gradient_steps: int, batch_size: int = 100) -> None:
        """
        As :meth:`stable_baselines3.DQN.train` and :meth:`sb3_contrib.QRDQN.train`, except that the targets come from
        :meth:`_multistep_target` (the backbone's :meth:`_loss` compares them with the online network).
        """
        self.policy.set_training_mode(True)
        self._update_learning_rate(self.policy.optimizer)
        max_grad_norm = self.max_grad_norm

        losses = []
        for _ in range(gradient_steps):
            replay_data = self._sample_segments(batch_size)
            with th.no_grad():
                result = self._multistep_target(replay_data)
            self._accumulate_trace_stats(result, replay_data.mask)
            loss = self._loss(replay_data, result.targets)
            losses.append(loss.item())

            self.policy.optimizer.zero_grad()
            loss.backward()
            if max_grad_norm is not None:
                th.nn.utils.clip_grad_norm_(self.policy.parameters(), max_grad_norm)
            self.policy.optimizer.step()

        self._n_updates += gradient_steps

        self.logger.record("train/n_updates", self._n_updates, exclude="tensorboard")
        self.logger.record("train/loss", np.mean(losses))
        self._record_trace_stats()

    def _sample_with_log_prob(
        self, learning_starts: int, action_noise: ActionNoise | None, n_envs: int
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        warmup = self._in_warmup(learning_starts)
        action, buffer_action = self._host_sample_action(learning_starts, action_noise, n_envs)
        n_actions = int(self.action_space.n)
        actions = np.asarray(buffer_action).reshape(-1)
        if warmup:
            return action, buffer_action, np.full(actions.shape, -math.log(n_actions), dtype=np.float32)
        epsilon = float(self.exploration_rate)
        with th.no_grad():
            greedy = self._online_greedy(self._observation_tensor()).cpu().numpy().reshape(-1)
        prob = epsilon / n_actions + (1.0 - epsilon) * (actions == greedy)
        with np.errstate(divide="ignore"):
            return action, buffer_action, np.log(prob).astype(np.float32)

    def _target_policy(self, batch: TargetBatch) -> TargetPolicy:
        """
        Greedy for the target network: ``log pi(a_{i+1} | s_{i+1})`` is 0 if ``a_{i+1}`` is its greedy action at
        ``s_{i+1}`` (greedy for the mean over quantiles), ``-inf`` otherwise. One target-network pass over the valid
        rows; its values and greedy actions are kept for :meth:`_target_values`.
        """
        data, rows = batch.data, batch.rows
        observations = take_rows(data.next_observations, rows.valid, every_row=rows.valid_every_row)
        values = self._target_values_at(observations)  # [n_valid, N, A]
        greedy = values.mean(dim=1).argmax(dim=1)  # [n_valid]
        successor = rows.successors(data.actions).reshape(-1).long()  # a_{i+1} beside s_{i+1}
        return TargetPolicy(th.where(successor == greedy, 0.0, -math.inf), (values, greedy))

    def _target_values(self, batch: TargetBatch, plan: TargetPlan) -> tuple[th.Tensor, th.Tensor | None]:
        """
        ``V(s_{i+1}) = Qbar(s_{i+1}, greedy)`` ``[n_v, N]`` and ``q_taken = Qbar(s_j, a_j)`` ``[n_q, N]``. Operators
        that read ``q_taken`` get one target-network pass over the valid rows (``s_j`` is ``s_{i+1}`` of row
        ``j - 1``), shared with :meth:`_target_policy`; the others one pass over the bootstrap rows.
        """
        data, rows = batch.data, batch.rows
        if batch.policy is None and plan.q_index is not None:
            batch.policy = self._target_policy(batch)
        if batch.policy is None:
            v_rows, v_back = rows.distinct(plan.v_index)  # once per stored step where segments share steps (chunks)
            # (v_back is None: the rows are v_index itself, in its order, so the plan's guarantee holds for them)
            observations = take_rows(data.next_observations, v_rows, every_row=plan.v_every_row and v_back is None)
            values = self._target_values_at(observations)
            bootstrap = _gather_actions(values, values.mean(dim=1).argmax(dim=1))
            return (bootstrap if v_back is None else bootstrap[v_back]), None
        values, greedy = batch.policy.state
        keep = rows.position(plan.v_index)
        bootstrap = _gather_actions(values[keep], greedy[keep])
        if plan.q_index is None:
            return bootstrap, None
        taken = take_rows(data.actions, plan.q_index).reshape(-1).long()  # a_j
        return bootstrap, _gather_actions(values[rows.position(plan.q_index - 1)], taken)


def _gather_actions(values: th.Tensor, actions: th.Tensor) -> th.Tensor:
    """``values[n, :, actions[n]]``: ``[n, N, A]`` and ``[n]`` to ``[n, N]``."""
    index = actions[:, None, None].expand(values.shape[0], values.shape[1], 1)
    return values.gather(dim=2, index=index).squeeze(dim=2)
