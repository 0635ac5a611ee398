"""
The behaviour densities of the Box backbones: ``log beta`` of the stored actions, including SB3's uniform warm-up and
Gaussian action noise (:class:`ContinuousMultiStepMixin`), and that of SB3's squashed-Gaussian actor with an entropy
bonus, SAC's (:class:`SoftActorMixin`). The targets are each backbone's own (its module).
"""

from __future__ import annotations

from abc import abstractmethod
from typing import Any

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.distributions import SquashedDiagGaussianDistribution
from stable_baselines3.common.noise import ActionNoise
from stable_baselines3.common.preprocessing import get_action_dim

from sb3_t4.algorithms.base import MultiStepMixin
from sb3_t4.algorithms.rows import RowSet, SegmentRows
from sb3_t4.buffers import SequenceSamples
from sb3_t4.densities import (
    is_gaussian_noise,
    noise_gaussian,
    squashed_gaussian_log_prob_np,
    uniform_log_prob,
    uniform_plus_noise_log_prob,
)
from sb3_t4.operators import TraceOperator, operator_class

__all__ = ["ContinuousMultiStepMixin", "SoftActorMixin", "check_behaviour_noise"]


class ContinuousMultiStepMixin(MultiStepMixin):
    """
    :class:`~sb3_t4.algorithms.base.MultiStepMixin` for Box actions.

    ``log beta`` of a buffer action: SB3's uniform warm-up draw on ``[-1, 1]^d`` (convolved with the
    action noise, if any), then the density of the backbone's action selection (:meth:`_act_with_log_prob`), computed
    in the pass that selects the action.
    """

    # the backbone's
    actor: Any  # (each backbone's own actor class)
    action_space: spaces.Box

    @property
    def _action_shape(self) -> tuple[int, ...]:
        return self.action_space.shape

    def _sample_with_log_prob(
        self, learning_starts: int, action_noise: ActionNoise | None, n_envs: int
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """
        SB3's action selection with ``log beta`` of the buffer action from the same actor pass; operators that never
        read ``log beta`` get NaN and SB3's own ``_sample_action``, at no extra cost.
        """
        action_dim = get_action_dim(self.action_space)
        if not self.trace_operator.reads_behaviour:
            action, buffer_action = self._host_sample_action(learning_starts, action_noise, n_envs)
            return action, buffer_action, np.full(n_envs, np.nan, dtype=np.float32)
        # Read the noise's distribution before it is drawn (Ornstein-Uhlenbeck steps when called)
        noise = None if action_noise is None else noise_gaussian(action_noise, n_envs, action_dim)
        if not self._in_warmup(learning_starts):
            buffer_action, log_prob = self._act_with_log_prob(action_noise, noise)
            return self.policy.unscale_action(buffer_action), buffer_action, log_prob
        action, buffer_action = self._host_sample_action(learning_starts, action_noise, n_envs)
        if action_noise is None:
            return action, buffer_action, uniform_log_prob(n_envs, action_dim)
        if noise is None:
            return action, buffer_action, np.full(n_envs, np.nan, dtype=np.float32)
        actions = th.as_tensor(np.asarray(buffer_action, dtype=np.float64).reshape(n_envs, action_dim))
        log_prob = uniform_plus_noise_log_prob(actions, th.as_tensor(noise[0]), th.as_tensor(noise[1])).numpy()
        return action, buffer_action, log_prob

    def _evaluation_mode(self) -> None:
        """
        ``policy.set_training_mode(False)``, skipped when the policy and its actor are in evaluation mode already:
        SB3's ``collect_rollouts`` has just set it before every action, and another call walks every module again
        (about 0.1 ms per env step on CPU).
        """
        if self.policy.training or self.actor.training:
            self.policy.set_training_mode(False)

    def _scaled_policy_action(self, actions: th.Tensor, action_noise: ActionNoise | None) -> np.ndarray:
        """
        The buffer action (scaled to ``[-1, 1]``) that SB3's ``_sample_action`` makes of the actor's ``actions``: the
        same numpy round trip through the env's bounds as ``predict`` then ``scale_action``, plus the action noise.
        """
        unscaled = self.policy.unscale_action(actions.cpu().numpy().reshape((-1, *self._action_shape)))
        scaled = self.policy.scale_action(unscaled)
        if action_noise is not None:
            scaled = np.clip(scaled + action_noise(), -1, 1)
        return scaled

    @abstractmethod
    def _act_with_log_prob(
        self, action_noise: ActionNoise | None, noise: tuple[np.ndarray, np.ndarray] | None
    ) -> tuple[np.ndarray, np.ndarray]:
        """
        One actor pass at the current observation: the buffer action ``[n_envs, d]`` drawn as SB3's ``_sample_action``
        draws it after warm-up (the same random numbers) and its ``log beta`` ``[n_envs]`` (NaN where unknown).

        :param noise: mean and std ``[n_envs, d]`` of the action noise's next draw (``None`` without noise)
        """


def check_behaviour_noise(operator: str | TraceOperator, action_noise: ActionNoise | None) -> None:
    """Refuse action noise whose density is unknown when the operator reads the behaviour policy."""
    cls = operator_class(operator)
    if "log_mu" in cls.reads and not is_gaussian_noise(action_noise):
        raise ValueError(
            f"operator {cls.name!r} reads the behaviour log-probability, which is unknown for "
            f"{type(action_noise).__name__}; use NormalActionNoise, OrnsteinUhlenbeckActionNoise or no noise"
        )


class SoftActorMixin(ContinuousMultiStepMixin):
    """
    The behaviour density of SB3's squashed-Gaussian actor with an entropy bonus, for the backbones whose actor it is
    (SAC's family; one with batch normalisation acts in evaluation mode): the refusals of the densities it cannot give
    (gSDE, extra action noise) and ``log beta`` of the executed action from the acting pass. Each backbone evaluates
    ``log pi`` and its bootstrap samples in its own target.
    """

    use_sde: bool

    def _check_backbone_arguments(self, operator: str | TraceOperator, arguments: dict[str, Any]) -> None:
        if operator_class(operator).reads & {"log_mu", "log_pi"}:
            if arguments["use_sde"]:
                raise ValueError(
                    f"operator {operator_class(operator).name!r} reads policy densities, which gSDE's correlated "
                    "exploration does not provide; use use_sde=False or operator='nstep'/'pql'/'one_step'"
                )
            if arguments["action_noise"] is not None:
                raise ValueError(
                    f"operator {operator_class(operator).name!r} reads the behaviour density, which is unknown for "
                    f"{self._backbone.__name__} with extra action noise (a squashed Gaussian convolved with the noise); "
                    "use action_noise=None"
                )

    def _act_with_log_prob(
        self, action_noise: ActionNoise | None, noise: tuple[np.ndarray, np.ndarray] | None
    ) -> tuple[np.ndarray, np.ndarray]:
        # As SAC.predict: the squashed Gaussian's sample; log beta is its density at the stored (float32) action
        # (evaluated in numpy: the few values of one env step cost less there than the torch dispatch of the formula)
        self._evaluation_mode()
        with th.no_grad():
            mean, log_std, kwargs = self.actor.get_action_dist_params(self._observation_tensor())
            dist = self.actor.action_dist.proba_distribution(mean, log_std, **kwargs)
            buffer_action = self._scaled_policy_action(dist.get_actions(deterministic=False), action_noise)
        if self.use_sde or action_noise is not None:  # unknown density (refused for the operators that read it)
            return buffer_action, np.full(buffer_action.shape[0], np.nan, dtype=np.float32)
        log_prob = squashed_gaussian_log_prob_np(
            buffer_action.astype(np.float32), mean.cpu().numpy(), log_std.cpu().numpy(), self.actor.action_dist.epsilon
        )
        return buffer_action, log_prob.astype(np.float32)

    def _target_policy(
        self, rows: SegmentRows, data: SequenceSamples
    ) -> tuple[SquashedDiagGaussianDistribution | None, th.Tensor | None]:
        """
        The target policy pi at ``s_1 .. s_{L-1}``, for the operators that read it: the current actor's distribution at
        ``s_{i+1}`` of every valid row of ``rows`` and ``log pi(a_j | s_j)``, step-indexed ``[B, K]``; ``None, None``
        for the other operators.
        """
        if not self.trace_operator.reads_target_policy:
            return None, None
        mean, log_std, _ = self.actor.get_action_dist_params(rows.valid_rows.take(data.next_observations))
        policy = self.actor.action_dist.proba_distribution(mean, log_std)
        return policy, rows.to_steps(policy.log_prob(rows.successors(data.actions)))

    def _bootstrap_actions(
        self,
        policy: SquashedDiagGaussianDistribution | None,
        rows: SegmentRows,
        bootstrap: RowSet,
        observations: th.Tensor,
    ) -> tuple[th.Tensor, th.Tensor]:
        """
        ``a~ ~ pi(. | s_{i+1})`` and ``log pi(a~ | s_{i+1})`` at the rows of ``bootstrap``, whose ``s_{i+1}`` are
        ``observations``: from pi's distribution where :meth:`_target_policy` evaluated it (one draw per valid row, those
        of ``bootstrap`` kept), otherwise from an actor pass at ``observations`` (with gSDE, from its latent features).
        """
        if policy is None:
            mean, log_std, dist_kwargs = self.actor.get_action_dist_params(observations)
            return self.actor.action_dist.log_prob_from_params(mean, log_std, **dist_kwargs)
        keep = rows.position(bootstrap.flat)
        all_actions = policy.sample()
        return all_actions[keep], policy.log_prob(all_actions, policy.gaussian_actions)[keep]
