"""What the discrete-action multi-step backbones (DQN, QR-DQN) share: epsilon-greedy densities and targets."""

from __future__ import annotations

import math

import numpy as np
import torch as th
from stable_baselines3.common.noise import ActionNoise

from sb3_t4.buffers import SequenceSamples
from sb3_t4.common import MultiStepMixin, scatter_rows, successor_to_step
from sb3_t4.operators import TraceResult, effective_lengths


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

    def _target_values(self, observations: th.Tensor) -> th.Tensor:
        """Target-network values ``[n, N, |A|]`` (``N = 1`` for a scalar Q-network)."""
        raise NotImplementedError

    def _online_greedy(self, observations: th.Tensor) -> th.Tensor:
        """The greedy action ``[n]`` of the online network, as ``predict`` picks it."""
        raise NotImplementedError

    def _behaviour_log_prob(
        self,
        buffer_action: np.ndarray,
        warmup: bool,
        action_noise: ActionNoise | None,
        noise: tuple[np.ndarray, np.ndarray] | None,
    ) -> np.ndarray:
        n_actions = int(self.action_space.n)  # type: ignore[attr-defined]
        actions = np.asarray(buffer_action).reshape(-1)
        if warmup:
            return np.full(actions.shape, -math.log(n_actions), dtype=np.float32)
        epsilon = float(self.exploration_rate)  # type: ignore[attr-defined]
        with th.no_grad():
            greedy = self._online_greedy(self._observation_tensor()).cpu().numpy().reshape(-1)
        prob = epsilon / n_actions + (1.0 - epsilon) * (actions == greedy)
        with np.errstate(divide="ignore"):
            return np.log(prob).astype(np.float32)

    def _multistep_target(self, data: SequenceSamples) -> tuple[th.Tensor, TraceResult]:
        """
        Targets ``[B, N]`` (one per quantile; ``N = 1`` for DQN) and the per-segment trace result.

        One target-network pass over ``s_1 .. s_L`` gives the bootstrap values
        ``V(s_{i+1}) = Qbar(s_{i+1}, greedy)``, ``q_taken[j] = Qbar(s_j, a_j)`` and
        ``log_pi[j]`` (0 if ``a_j`` is greedy, ``-inf`` otherwise); operators that read
        neither are evaluated at the bootstrap rows only. Quantiles are extra batch
        entries of the operator; the traces (for T4, its draws and truncation point) are
        computed once per segment and shared by all its quantiles.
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
            n_quantiles = values.shape[1]
            greedy = values.mean(dim=1).argmax(dim=1)  # [n_valid]
            successor = th.roll(actions, shifts=-1, dims=1)[mask]  # a_{i+1} beside s_{i+1}
            log_pi = successor_to_step(mask, th.where(successor == greedy, 0.0, -math.inf))
            successor_q = _gather_actions(values, successor)  # [n_valid, N]
            bootstrap_all = _gather_actions(values, greedy)  # [n_valid, N]
        log_mu = data.log_probs if op.reads_behaviour else None
        traces = op.traces(mask, log_pi=log_pi, log_mu=log_mu)
        v_rows, q_rows = self._target_rows(data, traces.coefs)

        if needs_all_rows:
            bootstrap = bootstrap_all[v_rows[mask]]
        else:
            values = self._target_values(data.next_observations[v_rows])
            n_quantiles = values.shape[1]
            bootstrap = _gather_actions(values, values.mean(dim=1).argmax(dim=1))
        next_values = scatter_rows(v_rows, bootstrap)  # [B, K, N]
        q_taken = None
        if q_rows is not None:
            assert successor_q is not None
            q_taken = successor_to_step(mask, successor_q)  # [B, K, N]

        def per_quantile(x: th.Tensor) -> th.Tensor:  # [B, K] -> [B * N, K]
            return x.repeat_interleave(n_quantiles, dim=0)

        def quantiles_first(x: th.Tensor) -> th.Tensor:  # [B, K, N] -> [B * N, K]
            return x.permute(0, 2, 1).reshape(batch * n_quantiles, horizon)

        targets = op.returns(
            per_quantile(data.rewards),
            per_quantile(data.terminations),
            per_quantile(data.mask),
            quantiles_first(next_values),
            None if q_taken is None else quantiles_first(q_taken),
            per_quantile(traces.coefs),
        )
        result = TraceResult(targets, effective_lengths(traces.coefs), traces.coefs, traces.disagreement)
        return targets.reshape(batch, n_quantiles), result


def _gather_actions(values: th.Tensor, actions: th.Tensor) -> th.Tensor:
    """``values[n, :, actions[n]]``: ``[n, N, A]`` and ``[n]`` to ``[n, N]``."""
    index = actions[:, None, None].expand(values.shape[0], values.shape[1], 1)
    return values.gather(dim=2, index=index).squeeze(dim=2)
