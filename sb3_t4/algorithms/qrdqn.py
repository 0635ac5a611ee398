"""QR-DQN (sb3-contrib) with multi-step targets from a trace operator (T4 by default)."""

from __future__ import annotations

from typing import Any, ClassVar, TypeVar

import numpy as np
import torch as th
from sb3_contrib import QRDQN
from sb3_contrib.common.utils import quantile_huber_loss
from sb3_contrib.qrdqn.policies import CnnPolicy, MlpPolicy, MultiInputPolicy, QRDQNPolicy
from stable_baselines3.common.buffers import ReplayBuffer
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.type_aliases import GymEnv, MaybeCallback, Schedule

from sb3_t4.algorithms.discrete import DiscreteMultiStepMixin
from sb3_t4.buffers import SequenceSamples
from sb3_t4.operators import TraceOperator

__all__ = ["QRDQNMultiStep"]

SelfQRDQNMultiStep = TypeVar("SelfQRDQNMultiStep", bound="QRDQNMultiStep")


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
    :param disagreement: T4's disagreement proxy: ``"paper"`` (Eq. 16) or ``"coupling"``

    The remaining parameters are QR-DQN's, unchanged (see :class:`sb3_contrib.QRDQN`),
    except ``n_steps``, which must stay 1, and ``replay_buffer_class``, which must be a
    :class:`~sb3_t4.SequenceReplayBuffer`.
    """

    policy_aliases: ClassVar[dict[str, type[BasePolicy]]] = {
        "MlpPolicy": MlpPolicy,
        "CnnPolicy": CnnPolicy,
        "MultiInputPolicy": MultiInputPolicy,
    }
    policy: QRDQNPolicy

    def __init__(
        self,
        policy: str | type[QRDQNPolicy],
        env: GymEnv | str,
        learning_rate: float | Schedule = 5e-5,
        buffer_size: int = 1_000_000,
        learning_starts: int = 100,
        batch_size: int = 32,
        tau: float = 1.0,
        gamma: float = 0.99,
        train_freq: int | tuple[int, str] = 4,
        gradient_steps: int = 1,
        replay_buffer_class: type[ReplayBuffer] | None = None,
        replay_buffer_kwargs: dict[str, Any] | None = None,
        optimize_memory_usage: bool = False,
        n_steps: int = 1,
        target_update_interval: int = 10000,
        exploration_fraction: float = 0.005,
        exploration_initial_eps: float = 1.0,
        exploration_final_eps: float = 0.01,
        max_grad_norm: float | None = None,
        stats_window_size: int = 100,
        tensorboard_log: str | None = None,
        policy_kwargs: dict[str, Any] | None = None,
        verbose: int = 0,
        seed: int | None = None,
        device: th.device | str = "auto",
        operator: str | TraceOperator = "t4",
        cap_length: int = 5,
        lambda_: float = 0.7,
        disagreement: str = "paper",
        _init_setup_model: bool = True,
    ) -> None:
        replay_buffer_class, replay_buffer_kwargs = self._init_multistep(
            operator, cap_length, lambda_, disagreement, gamma, buffer_size, n_steps, replay_buffer_class, replay_buffer_kwargs
        )
        super().__init__(
            policy,
            env,
            learning_rate=learning_rate,
            buffer_size=buffer_size,
            learning_starts=learning_starts,
            batch_size=batch_size,
            tau=tau,
            gamma=gamma,
            train_freq=train_freq,
            gradient_steps=gradient_steps,
            replay_buffer_class=replay_buffer_class,
            replay_buffer_kwargs=replay_buffer_kwargs,
            optimize_memory_usage=optimize_memory_usage,
            n_steps=1,
            target_update_interval=target_update_interval,
            exploration_fraction=exploration_fraction,
            exploration_initial_eps=exploration_initial_eps,
            exploration_final_eps=exploration_final_eps,
            max_grad_norm=max_grad_norm,
            stats_window_size=stats_window_size,
            tensorboard_log=tensorboard_log,
            policy_kwargs=policy_kwargs,
            verbose=verbose,
            seed=seed,
            device=device,
            _init_setup_model=False,
        )
        if _init_setup_model:
            self._setup_model()

    def _target_values(self, observations: th.Tensor) -> th.Tensor:
        return self.quantile_net_target(observations)

    def _online_greedy(self, observations: th.Tensor) -> th.Tensor:
        return self.quantile_net(observations).mean(dim=1).argmax(dim=1)

    def train(self, gradient_steps: int, batch_size: int = 100) -> None:
        """As :meth:`sb3_contrib.QRDQN.train`, except the target quantiles come from :meth:`_multistep_target`."""
        self.policy.set_training_mode(True)
        self._update_learning_rate(self.policy.optimizer)

        losses = []
        for _ in range(gradient_steps):
            replay_data: SequenceSamples = self.replay_buffer.sample(batch_size, env=self._vec_normalize_env)  # type: ignore[union-attr,assignment]
            with th.no_grad():
                result = self._multistep_target(replay_data)
                target_quantiles = result.targets  # [B, N]
            self._accumulate_trace_stats(result, replay_data.mask)

            current_quantiles = self.quantile_net(replay_data.observations[:, 0])
            actions = replay_data.actions[:, 0, :, None].long().expand(batch_size, self.n_quantiles, 1)
            current_quantiles = th.gather(current_quantiles, dim=2, index=actions).squeeze(dim=2)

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

    def learn(
        self: SelfQRDQNMultiStep,
        total_timesteps: int,
        callback: MaybeCallback = None,
        log_interval: int = 4,
        tb_log_name: str = "QRDQNMultiStep",
        reset_num_timesteps: bool = True,
        progress_bar: bool = False,
    ) -> SelfQRDQNMultiStep:
        return super().learn(
            total_timesteps=total_timesteps,
            callback=callback,
            log_interval=log_interval,
            tb_log_name=tb_log_name,
            reset_num_timesteps=reset_num_timesteps,
            progress_bar=progress_bar,
        )
