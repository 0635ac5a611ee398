"""DQN with multi-step targets from a trace operator (T4 by default)."""

from __future__ import annotations

from typing import Any, ClassVar, TypeVar

import numpy as np
import torch as th
from stable_baselines3 import DQN
from stable_baselines3.common.buffers import ReplayBuffer
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.type_aliases import GymEnv, MaybeCallback, Schedule
from stable_baselines3.dqn.policies import CnnPolicy, DQNPolicy, MlpPolicy, MultiInputPolicy
from torch.nn import functional as F

from sb3_t4.algorithms.discrete import DiscreteMultiStepMixin
from sb3_t4.buffers import SequenceSamples
from sb3_t4.operators import TraceOperator

__all__ = ["DQNMultiStep"]

SelfDQNMultiStep = TypeVar("SelfDQNMultiStep", bound="DQNMultiStep")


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
    :param disagreement: T4's disagreement proxy: ``"paper"`` (Eq. 16) or ``"coupling"``

    The remaining parameters are DQN's, unchanged (see :class:`stable_baselines3.DQN`),
    except ``n_steps``, which must stay 1, and ``replay_buffer_class``, which must be a
    :class:`~sb3_t4.SequenceReplayBuffer`.
    """

    policy_aliases: ClassVar[dict[str, type[BasePolicy]]] = {
        "MlpPolicy": MlpPolicy,
        "CnnPolicy": CnnPolicy,
        "MultiInputPolicy": MultiInputPolicy,
    }
    policy: DQNPolicy

    def __init__(
        self,
        policy: str | type[DQNPolicy],
        env: GymEnv | str,
        learning_rate: float | Schedule = 1e-4,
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
        exploration_fraction: float = 0.1,
        exploration_initial_eps: float = 1.0,
        exploration_final_eps: float = 0.05,
        max_grad_norm: float = 10,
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
        return self.q_net_target(observations)[:, None, :]

    def _online_greedy(self, observations: th.Tensor) -> th.Tensor:
        return self.q_net(observations).argmax(dim=1)

    def train(self, gradient_steps: int, batch_size: int = 100) -> None:
        """As :meth:`stable_baselines3.DQN.train`, except the target comes from :meth:`_multistep_target`."""
        self.policy.set_training_mode(True)
        self._update_learning_rate(self.policy.optimizer)

        losses = []
        for _ in range(gradient_steps):
            replay_data: SequenceSamples = self.replay_buffer.sample(batch_size, env=self._vec_normalize_env)  # type: ignore[union-attr,assignment]
            with th.no_grad():
                result = self._multistep_target(replay_data)
                target_q_values = result.targets  # [B, 1]
            self._accumulate_trace_stats(result, replay_data.mask)

            current_q_values = self.q_net(replay_data.observations[:, 0])
            current_q_values = th.gather(current_q_values, dim=1, index=replay_data.actions[:, 0].long())

            loss = F.smooth_l1_loss(current_q_values, target_q_values)
            losses.append(loss.item())

            self.policy.optimizer.zero_grad()
            loss.backward()
            th.nn.utils.clip_grad_norm_(self.policy.parameters(), self.max_grad_norm)
            self.policy.optimizer.step()

        self._n_updates += gradient_steps

        self.logger.record("train/n_updates", self._n_updates, exclude="tensorboard")
        self.logger.record("train/loss", np.mean(losses))
        self._record_trace_stats()

    def learn(
        self: SelfDQNMultiStep,
        total_timesteps: int,
        callback: MaybeCallback = None,
        log_interval: int = 4,
        tb_log_name: str = "DQNMultiStep",
        reset_num_timesteps: bool = True,
        progress_bar: bool = False,
    ) -> SelfDQNMultiStep:
        return super().learn(
            total_timesteps=total_timesteps,
            callback=callback,
            log_interval=log_interval,
            tb_log_name=tb_log_name,
            reset_num_timesteps=reset_num_timesteps,
            progress_bar=progress_bar,
        )
