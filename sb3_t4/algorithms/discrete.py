"""The discrete-action part of the multi-step backbones DQN and QR-DQN: epsilon-greedy densities, greedy targets."""

from __future__ import annotations

import math
from abc import abstractmethod

import numpy as np
import torch as th
from stable_baselines3.common.noise import ActionNoise

from sb3_t4.algorithms.base import MultiStepMixin, scatter_rows, successor_to_step
from sb3_t4.buffers import SequenceSamples
from sb3_t4.operators import TraceResult

__all__ = ["DiscreteMultiStepMixin"]


class DiscreteMultiStepMixin(MultiStepMixin):
    """
    Shared by :class:`~sb3_t4.DQNMultiStep` and :class:`~sb3_t4.QRDQNMultiStep`.

    Behaviour: SB3's epsilon-greedy, so ``beta(a | s) = eps / |A| + (1 - eps) 1[a = argmax_a Q(s, a)]``
    with the schedule's current ``eps`` (uniform ``1 / |A|`` during warm-up).

    Target policy: greedy with respect to the target network, so that
    ``V(s) = max_a Qbar(s, a) = E_pi Qbar(s, .)`` and the operators keep ``Q^pi`` as their
    fixed point; ``log pi(a | s)`` is then 0 on the greedy action and ``-inf`` elsewhere.
    A backbone implements :meth:`_target_values` (``[n, N, |A|]``, ``N`` quantiles, 1 for
    DQN) and :meth:`_online_greedy`.
    """

    # the backbone's (DQN's, QR-DQN's)
    max_grad_norm: float | None
    exploration_rate: float

    @abstractmethod
    def _target_values(self, observations: th.Tensor) -> th.Tensor:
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
            replay_data: SequenceSamples = self.replay_buffer.sample(  # type: ignore[union-attr,assignment,call-arg]
                batch_size, env=self._vec_normalize_env, length=self.trace_operator.max_length
            )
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
        n_actions = int(self.action_space.n)  # type: ignore[attr-defined]
        actions = np.asarray(buffer_action).reshape(-1)
        if warmup:
            return action, buffer_action, np.full(actions.shape, -math.log(n_actions), dtype=np.float32)
        epsilon = float(self.exploration_rate)
        with th.no_grad():
            greedy = self._online_greedy(self._observation_tensor()).cpu().numpy().reshape(-1)
        prob = epsilon / n_actions + (1.0 - epsilon) * (actions == greedy)
        with np.errstate(divide="ignore"):
            return action, buffer_action, np.log(prob).astype(np.float32)

    def _multistep_target(self, data: SequenceSamples, ent_coef: th.Tensor | None = None) -> TraceResult:
        """
        Targets ``[B, N]`` (one per quantile; ``N = 1`` for DQN) in the per-segment trace result.

        One target-network pass over ``s_1 .. s_L`` gives the bootstrap values
        ``V(s_{i+1}) = Qbar(s_{i+1}, greedy)``, ``q_taken[j] = Qbar(s_j, a_j)`` and
        ``log_pi[j]`` (0 if ``a_j`` is greedy, ``-inf`` otherwise); operators that read
        neither are evaluated at the bootstrap rows only. Quantiles are extra columns of the
        operator (:meth:`~sb3_t4.operators.TraceOperator.complete`); the traces (for T4, its
        draws and truncation point) are computed once per segment and shared by all its quantiles.
        """
        op = self.trace_operator
        mask = data.mask > 0  # [B, K]
        batch, horizon = mask.shape
        actions = data.actions.reshape(batch, horizon).long()  # [B, K]
        needs_all_rows = op.reads_target_policy or "q_taken" in op.reads
        log_pi = None
        successor_q = None
        if needs_all_rows:
            values = self._target_values(data.next_observations[mask])  # [n_valid, N, A]
            greedy = values.mean(dim=1).argmax(dim=1)  # [n_valid]
            successor = th.roll(actions, shifts=-1, dims=1)[mask]  # a_{i+1} beside s_{i+1}
            log_pi = successor_to_step(mask, th.where(successor == greedy, 0.0, -math.inf))
            successor_q = _gather_actions(values, successor)  # [n_valid, N]
            bootstrap_all = _gather_actions(values, greedy)  # [n_valid, N]
        log_mu = data.log_probs if op.reads_behaviour else None
        traces = op.traces(mask, log_pi=log_pi, log_mu=log_mu)
        v_rows, q_rows, lengths = self._target_rows(traces.coefs)

        if needs_all_rows:
            bootstrap = bootstrap_all[v_rows[mask]]
        else:
            values = self._target_values(data.next_observations[v_rows])
            bootstrap = _gather_actions(values, values.mean(dim=1).argmax(dim=1))
        next_values = scatter_rows(v_rows, bootstrap)  # [B, K, N]
        q_taken = None
        if q_rows is not None:
            assert successor_q is not None
            q_taken = successor_to_step(mask, successor_q)  # [B, K, N]
        return op.complete(traces, data.rewards, data.terminations, data.mask, next_values, q_taken, lengths)


def _gather_actions(values: th.Tensor, actions: th.Tensor) -> th.Tensor:
    """``values[n, :, actions[n]]``: ``[n, N, A]`` and ``[n]`` to ``[n, N]``."""
    index = actions[:, None, None].expand(values.shape[0], values.shape[1], 1)
    return values.gather(dim=2, index=index).squeeze(dim=2)
