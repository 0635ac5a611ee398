"""
What every multi-step backbone shares, whatever its action space: the trace arguments and the operator, ``log beta`` of
each executed action for the buffer, the sampling of segments, the trace statistics and persistence.

The behaviour densities of each action space are :mod:`sb3_t4.algorithms.continuous` and
:mod:`sb3_t4.algorithms.discrete`; each backbone's module writes its own ``train`` and critic target, in the row dialect
of :mod:`sb3_t4.algorithms.rows`.
"""

from __future__ import annotations

import copy
import inspect
import pathlib
import random
import warnings
from abc import abstractmethod
from collections.abc import Iterable
from typing import TYPE_CHECKING, Any, ClassVar, TypeVar, cast

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.buffers import DictReplayBuffer, ReplayBuffer
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.noise import ActionNoise
from stable_baselines3.common.type_aliases import MaybeCallback
from stable_baselines3.her.her_replay_buffer import HerReplayBuffer

from sb3_t4.algorithms.rows import SegmentRows, TargetPlan, plan_rows
from sb3_t4.buffers import SequenceDictReplayBuffer, SequenceReplayBuffer, SequenceSamples
from sb3_t4.operators import TRACE_ARGUMENTS, TraceOperator, TraceResult, make_operator, operator_class, operator_options

__all__ = ["MultiStepMixin", "fused_adam_supported", "random_state", "set_random_state", "use_fused_adam"]

_Self = TypeVar("_Self", bound="MultiStepMixin")

_SelfLoaded = TypeVar("_SelfLoaded", bound="MultiStepMixin")

if TYPE_CHECKING:
    # The mixin is always combined with an SB3 off-policy algorithm, whose attributes and methods it uses
    from stable_baselines3.common.off_policy_algorithm import OffPolicyAlgorithm as _Host
else:
    _Host = object


class MultiStepMixin(_Host):
    """
    The multi-step part of every backbone (:data:`sb3_t4.algorithms.backbones.BACKBONES`), placed before the SB3
    algorithm in the bases.

    - builds the trace operator with the algorithm's own ``gamma`` and the operator's own options
      (``operator_kwargs``);
    - records ``log beta(a | s)`` of every executed action beside it in the buffer;
    - samples the segments of a gradient step (:meth:`_sample_segments`; with ``chunk_length`` C > 1 in chunks of C
      consecutive starts);
    - keeps the parent's optimizer, made torch's fused implementation where that is the same optimizer with the same
      settings (:meth:`_setup_model`);
    - logs ``train/trace_length``, ``train/trace_coef``, for T4 ``train/disagreement`` and, with chunks,
      ``train/target_steps`` (stored steps evaluated per segment), from what the backbone's ``train`` accumulates.

    A backbone implements :meth:`_sample_with_log_prob` (through the continuous or discrete mixin) and its ``train``,
    whose critic target (its ``_multistep_target``) it writes top to bottom in its own module.
    """

    operator: str | TraceOperator
    cap_length: int
    lambda_: float
    operator_kwargs: dict[str, Any]
    #: ``C``, the chunk length of sequence sampling (1: independent segments; models saved before it existed load with 1)
    chunk_length: int = 1
    trace_operator: TraceOperator
    replay_buffer: SequenceReplayBuffer | None
    _last_log_prob: np.ndarray | None = None
    #: default ``tb_log_name`` of :meth:`learn`
    _default_tb_log_name: ClassVar[str] = "MultiStep"
    #: the SB3 algorithm the class extends (set for every concrete subclass)
    _backbone: ClassVar[type]

    def __init_subclass__(cls, **kwargs: Any) -> None:
        super().__init_subclass__(**kwargs)
        from stable_baselines3.common.base_class import BaseAlgorithm

        backbones = [c for c in cls.__mro__ if issubclass(c, BaseAlgorithm) and not issubclass(c, MultiStepMixin)]
        if backbones:  # a concrete algorithm: its SB3 backbone is the first SB3 class of its bases
            cls._backbone = backbones[0]
            # help() and inspect.signature show the backbone's arguments followed by the trace arguments
            cls.__signature__ = multistep_signature(backbones[0])  # type: ignore[attr-defined]

    def __init__(
        self,
        policy: Any,
        env: Any,
        *args: Any,
        operator: str | TraceOperator = "t4",
        cap_length: int = 5,
        lambda_: float = 0.7,
        operator_kwargs: dict[str, Any] | None = None,
        chunk_length: int = 1,
        **kwargs: Any,
    ) -> None:
        """
        The SB3 backbone's arguments, unchanged and under the same names (so that RL Zoo YAML and Optuna keys pass
        straight through), plus the trace arguments, keyword only (see the class docstring).
        """
        operator_kwargs = _with_deprecated_disagreement(operator, operator_kwargs, kwargs)
        # mypy reads ``__init__`` of a ``type[...]`` as an instance's; ``_backbone`` is the class itself
        bound = inspect.signature(self._backbone.__init__).bind(self, policy, env, *args, **kwargs)  # type: ignore[misc]
        bound.apply_defaults()
        arguments = {name: value for name, value in bound.arguments.items() if name != "self"}
        self._check_backbone_arguments(operator, arguments)
        setup_model = arguments.pop("_init_setup_model")
        replay_buffer_class, replay_buffer_kwargs = self._init_multistep(
            operator, cap_length, lambda_, operator_kwargs, arguments
        )
        self.chunk_length = _check_chunk_length(chunk_length)
        super().__init__(
            **{
                **arguments,
                "replay_buffer_class": replay_buffer_class,
                "replay_buffer_kwargs": replay_buffer_kwargs,
                "n_steps": 1,
                "_init_setup_model": False,
            }
        )
        if setup_model:
            self._setup_model()

    def _check_backbone_arguments(self, operator: str | TraceOperator, arguments: dict[str, Any]) -> None:
        """Refuse backbone arguments that contradict the operator (ValueError); the backbone's own rules."""

    def _init_multistep(
        self,
        operator: str | TraceOperator,
        cap_length: int,
        lambda_: float,
        operator_kwargs: dict[str, Any] | None,
        arguments: dict[str, Any],
    ) -> tuple[type[ReplayBuffer], dict[str, Any]]:
        """
        Validate and keep the trace arguments (before the backbone's ``__init__``): the operator is built once here
        with the backbone's ``gamma``, which validates the name, ``lambda_`` and the operator's own options.

        :param arguments: the backbone's arguments, bound
        :return: the replay buffer class and kwargs to hand to SB3 (``segment_length`` set to ``cap_length``)
        """
        make_operator(operator, arguments["gamma"], lambda_, **(operator_kwargs or {}))
        if not isinstance(cap_length, (int, np.integer)) or isinstance(cap_length, bool) or cap_length < 1:
            raise ValueError(f"cap_length must be an integer >= 1, got {cap_length!r}")
        if cap_length >= arguments["buffer_size"]:
            raise ValueError(f"cap_length ({cap_length}) must be smaller than buffer_size ({arguments['buffer_size']})")
        if arguments["n_steps"] != 1:
            raise ValueError(
                f"n_steps={arguments['n_steps']}: SB3's own n-step returns cannot be combined with a trace operator; "
                f"use operator='nstep' with cap_length={arguments['n_steps']} instead"
            )
        replay_buffer_class = arguments["replay_buffer_class"]
        if replay_buffer_class is None:
            replay_buffer_class = SequenceReplayBuffer  # SequenceDictReplayBuffer for Dict spaces, see _setup_model
        elif isinstance(replay_buffer_class, type) and issubclass(replay_buffer_class, HerReplayBuffer):
            raise ValueError(
                "HerReplayBuffer is not supported: its goal relabelling rewrites the goal of single transitions, while "
                "the trace operators read segments of stored episodes and their behaviour log-probabilities under the "
                "goal they were collected with; leave replay_buffer_class unset (Dict observation spaces then get a "
                "SequenceDictReplayBuffer, without relabelling)"
            )
        elif not (isinstance(replay_buffer_class, type) and issubclass(replay_buffer_class, SequenceReplayBuffer)):
            raise ValueError(
                "replay_buffer_class must be SequenceReplayBuffer, SequenceDictReplayBuffer or a subclass, "
                f"got {replay_buffer_class!r}"
            )
        kwargs = dict(arguments["replay_buffer_kwargs"] or {})
        if kwargs.get("segment_length", cap_length) != cap_length:
            raise ValueError(
                f"replay_buffer_kwargs['segment_length'] ({kwargs['segment_length']}) differs from cap_length ({cap_length}); "
                "the algorithm owns the segment length: set cap_length only"
            )
        kwargs["segment_length"] = cap_length
        self.operator = operator
        self.cap_length = int(cap_length)
        self.lambda_ = float(lambda_)
        self.operator_kwargs = dict(operator_kwargs or {})
        return replay_buffer_class, kwargs

    def _setup_model(self) -> None:
        if isinstance(self.observation_space, spaces.Dict) and self.replay_buffer_class is SequenceReplayBuffer:
            # The observation space is known only now (SB3's __init__ wraps the env)
            self.replay_buffer_class = SequenceDictReplayBuffer
        if self.replay_buffer is None and self.buffer_size == 1:
            # SB3's idiom for a model loaded for inference (``load(path, buffer_size=1)``, as RL Zoo's enjoy does):
            # the smallest buffer that holds a segment (construction refuses cap_length >= buffer_size)
            self.buffer_size = self.n_envs * (self.cap_length + 1)
        super()._setup_model()
        explicit = self.policy_kwargs
        if "optimizer_class" not in explicit and "optimizer_kwargs" not in explicit and fused_adam_supported(self.device):
            use_fused_adam(self.policy)
        self._build_operator()

    def _build_operator(self) -> None:
        legacy = self.__dict__.pop("disagreement", None)  # a model saved by sb3_t4 0.1.0 (load sets its attributes)
        if legacy is not None and "disagreement" in (operator_options(self.operator) or ()):
            self.operator_kwargs = {"disagreement": legacy, **getattr(self, "operator_kwargs", {})}
        self.trace_operator = make_operator(self.operator, self.gamma, self.lambda_, **self.operator_kwargs)
        self._reset_trace_stats()

    def learn(
        self: _Self,
        total_timesteps: int,
        callback: MaybeCallback = None,
        log_interval: int = 4,
        tb_log_name: str | None = None,
        reset_num_timesteps: bool = True,
        progress_bar: bool = False,
    ) -> _Self:
        """As the backbone's ``learn``; TensorBoard runs are named after the multi-step class by default."""
        return super().learn(
            total_timesteps=total_timesteps,
            callback=callback,
            log_interval=log_interval,
            tb_log_name=self._default_tb_log_name if tb_log_name is None else tb_log_name,
            reset_num_timesteps=reset_num_timesteps,
            progress_bar=progress_bar,
        )

    def _setup_learn(
        self,
        total_timesteps: int,
        callback: MaybeCallback = None,
        reset_num_timesteps: bool = True,
        tb_log_name: str = "run",
        progress_bar: bool = False,
    ) -> tuple[int, BaseCallback]:
        """
        As SB3's, with two differences that keep the segments and a continued run right:

        - when the environment is reset (a new run, or ``_last_obs`` discarded, as after ``load``), the newest stored
          transition of every env is marked as the end of its episode (:meth:`SequenceReplayBuffer.end_streams`), so that
          no segment runs from the old episode into the new one;
        - when it is not (``learn(..., reset_num_timesteps=False)`` continuing the same episodes), the action noise keeps
          its state (SB3 resets it at every ``learn``, which restarts an Ornstein-Uhlenbeck process mid-episode).
        """
        resets_env = reset_num_timesteps or self._last_obs is None
        noise = self.action_noise
        # SB3 may replace the noise (a VectorizedActionNoise for several envs) and then resets it: keep the first, undo
        # the second. A noise SB3 has just built is new anyway, and so is its state.
        kept = None if resets_env or noise is None else copy.deepcopy(noise.__dict__)
        result = super()._setup_learn(total_timesteps, callback, reset_num_timesteps, tb_log_name, progress_bar)
        if kept is not None and self.action_noise is noise:
            noise.__dict__.update(kept)
        if resets_env and isinstance(self.replay_buffer, SequenceReplayBuffer):
            self.replay_buffer.end_streams()
        return result

    # ------------------------------------------------------------------ collection

    def _sample_action(
        self, learning_starts: int, action_noise: ActionNoise | None = None, n_envs: int = 1
    ) -> tuple[np.ndarray, np.ndarray]:
        """As the backbone's, and also keeps ``log beta`` of the buffer action, which the buffer stores beside it."""
        action, buffer_action, log_prob = self._sample_with_log_prob(learning_starts, action_noise, n_envs)
        self._last_log_prob = np.asarray(log_prob, dtype=np.float32).reshape(n_envs)
        return action, buffer_action

    def _store_transition(self, replay_buffer: ReplayBuffer, *args: Any, **kwargs: Any) -> None:
        """As SB3's, then ``log beta`` of the actions just stored, from :meth:`_sample_action`."""
        super()._store_transition(replay_buffer, *args, **kwargs)
        if isinstance(replay_buffer, SequenceReplayBuffer):
            replay_buffer.set_newest_log_prob(self._last_log_prob)

    def _host_sample_action(
        self, learning_starts: int, action_noise: ActionNoise | None, n_envs: int
    ) -> tuple[np.ndarray, np.ndarray]:
        """The backbone's own ``_sample_action`` (SB3's), for :meth:`_sample_with_log_prob`."""
        return super()._sample_action(learning_starts, action_noise, n_envs)

    def _in_warmup(self, learning_starts: int) -> bool:
        """Whether SB3 draws the next action uniformly from the action space (its warm-up rule)."""
        use_sde = getattr(self, "use_sde", False) and getattr(self, "use_sde_at_warmup", False)
        return self.num_timesteps < learning_starts and not use_sde

    @abstractmethod
    def _sample_with_log_prob(
        self, learning_starts: int, action_noise: ActionNoise | None, n_envs: int
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(action, buffer_action, log beta(buffer_action | s) [n_envs])``, NaN where the density is unknown."""

    def _observation_tensor(self) -> th.Tensor:
        """The observation the policy saw (normalised when VecNormalize is used), as a tensor."""
        assert self._last_obs is not None, "no observation yet: learn() resets the environment first"
        obs_tensor, _ = self.policy.obs_to_tensor(self._last_obs)
        return cast(th.Tensor, obs_tensor)  # (a DictObs-like dict of tensors for Dict spaces, which the policy takes)

    # ------------------------------------------------------------------ training

    def _sample_segments(self, batch_size: int) -> SequenceSamples:
        """
        ``batch_size`` segments of at most the operator's ``max_length`` transitions, normalised as SB3 samples; in
        chunks of ``chunk_length`` consecutive starts when it is above 1 (sequence sampling).
        """
        assert isinstance(self.replay_buffer, SequenceReplayBuffer), "the multi-step algorithms sample segments"
        return self.replay_buffer.sample(
            batch_size, env=self._vec_normalize_env, length=self.trace_operator.max_length, chunk_length=self.chunk_length
        )

    def _segment_rows(self, data: SequenceSamples) -> SegmentRows:
        """The valid rows of ``data`` (one per stored step with chunks), counted in ``train/target_steps``."""
        rows = SegmentRows(data.mask > 0, data.storage_rows)
        self._target_steps += rows.valid.numel()
        return rows

    def _plan_rows(self, rows: SegmentRows, data: SequenceSamples, log_pi: th.Tensor | None) -> TargetPlan:
        """
        The operator's traces of ``data`` (``log_pi`` ``[B, K]`` where it reads the target policy, the behaviour's
        recorded ``log beta`` where it reads that) and the rows they read: the bootstrap rows and the steps they reach.
        """
        op = self.trace_operator
        traces = op.traces(rows.mask, log_pi=log_pi, log_mu=data.log_probs if op.reads_behaviour else None)
        return plan_rows(op, traces)

    def _reset_trace_stats(self) -> None:
        # Running sums over the gradient steps of one train() call, kept as tensors (no device sync per step):
        # [sum of lengths, sum of traces, trace entries(, sum of p)] over the valid j >= 1, and the segment count
        self._trace_stats: th.Tensor | None = None
        self._trace_segments = 0
        self._target_steps = 0  # the rows of SegmentRows.valid: every valid row, or one per stored step (chunks)

    def _accumulate_trace_stats(self, result: TraceResult, mask: th.Tensor) -> None:
        # Traces and p are zero at column 0 and past the valid length (the traces() contract), so their plain sums
        # are the sums over the valid j >= 1; the buffer's mask is a prefix of ones, so there are sum(mask) - B of them.
        columns = [result.lengths.sum().to(result.coefs.dtype), result.coefs.sum(), mask.sum() - mask.shape[0]]
        if result.disagreement_probs is not None:
            columns.append(result.disagreement_probs.nansum())
        stats = th.stack(columns)
        self._trace_stats = stats if self._trace_stats is None else self._trace_stats + stats
        self._trace_segments += result.lengths.numel()

    def _record_trace_stats(self) -> None:
        if self._trace_stats is not None and self._trace_segments > 0:
            sums = self._trace_stats.tolist()  # the one device sync of the train() call
            length_sum, coef_sum, coef_count = sums[:3]
            self.logger.record("train/trace_length", length_sum / self._trace_segments)
            if coef_count > 0:
                self.logger.record("train/trace_coef", coef_sum / coef_count)
                if len(sums) > 3:
                    self.logger.record("train/disagreement", sums[3] / coef_count)
            if self.chunk_length > 1:  # stored steps whose target inputs were evaluated, per segment
                self.logger.record("train/target_steps", self._target_steps / self._trace_segments)
        self._reset_trace_stats()

    # ------------------------------------------------------------------ persistence

    def load_replay_buffer(self, path: str | pathlib.Path | Any, truncate_last_traj: bool = True) -> None:
        """As SB3's, and checks that the buffer is a :class:`SequenceReplayBuffer` with ``segment_length == cap_length``."""
        super().load_replay_buffer(path, truncate_last_traj)
        buffer = self.replay_buffer
        if not isinstance(buffer, SequenceReplayBuffer):
            raise ValueError(f"expected a SequenceReplayBuffer, loaded {type(buffer).__name__}")
        if isinstance(buffer, DictReplayBuffer) != isinstance(self.observation_space, spaces.Dict):
            raise ValueError(
                f"the loaded {type(buffer).__name__} does not match the {type(self.observation_space).__name__} "
                "observation space of the model"
            )
        if buffer.segment_length != self.cap_length:
            raise ValueError(
                f"the loaded buffer's segment_length ({buffer.segment_length}) differs from cap_length ({self.cap_length})"
            )

    def _excluded_save_params(self) -> list[str]:
        runtime = ["trace_operator", "_trace_stats", "_trace_segments", "_target_steps", "_last_log_prob"]
        return [*super()._excluded_save_params(), *runtime]

    def save(
        self,
        path: str | pathlib.Path | Any,
        exclude: Iterable[str] | None = None,
        include: Iterable[str] | None = None,
    ) -> None:
        """
        As SB3's ``save``, plus the random states the run depends on (:func:`random_state`): those of Python,
        NumPy and PyTorch (T4's draws, SAC's samples, TD3's smoothing, the buffer's sampling) and of the action space
        (warm-up and epsilon-greedy draws), restored by :meth:`load` for a model with the same ``seed``.
        """
        self._rng_state = random_state(self)
        try:
            super().save(path, exclude=exclude, include=include)
        finally:
            del self._rng_state

    @classmethod
    def load(
        cls: type[_SelfLoaded],
        path: str | pathlib.Path | Any,
        env: Any = None,
        device: th.device | str = "auto",
        custom_objects: dict[str, Any] | None = None,
        print_system_info: bool = False,
        force_reset: bool = True,
        **kwargs: Any,
    ) -> _SelfLoaded:
        """
        As SB3's ``load``. SB3 then reseeds the global random generators with the model's ``seed``; when the model
        was saved with the same ``seed``, they are put back to their state at :meth:`save` instead, so that
        ``learn(..., reset_num_timesteps=False)`` draws the numbers the saved run would have drawn next (the
        environment's own state is not saved: see the README's "Resuming training").
        """
        model = super().load(
            path,
            env=env,
            device=device,
            custom_objects=custom_objects,
            print_system_info=print_system_info,
            force_reset=force_reset,
            **kwargs,
        )
        state = model.__dict__.pop("_rng_state", None)
        if state is not None and model.seed is not None and state.get("seed") == model.seed:
            set_random_state(model, state)
        return model


def random_state(model: MultiStepMixin) -> dict[str, Any]:
    """
    The random states a run draws from: Python's, NumPy's global, PyTorch's (CPU, and every CUDA device once CUDA is
    initialised) and the model's action space's, with the model's ``seed``.
    """
    cuda = None
    if th.cuda.is_available() and th.cuda.is_initialized():
        cuda = [state.numpy() for state in th.cuda.get_rng_state_all()]
    return {
        "seed": model.seed,
        "python": random.getstate(),
        "numpy": np.random.get_state(),
        "torch": th.get_rng_state().numpy(),
        "cuda": cuda,
        "action_space": model.action_space.np_random.bit_generator.state,
    }


def set_random_state(model: MultiStepMixin, state: dict[str, Any]) -> None:
    """Put back the states of :func:`random_state` (the CUDA ones only on a machine with as many CUDA devices)."""
    version, internal, gauss = state["python"]
    random.setstate((version, tuple(internal), gauss))
    np.random.set_state(state["numpy"])
    th.set_rng_state(th.from_numpy(np.array(state["torch"], dtype=np.uint8)))
    cuda = state["cuda"]
    if cuda is not None and th.cuda.is_available() and len(cuda) == th.cuda.device_count():
        th.cuda.set_rng_state_all([th.from_numpy(np.array(part, dtype=np.uint8)) for part in cuda])
    model.action_space.np_random.bit_generator.state = state["action_space"]


def fused_adam_supported(device: th.device | str) -> bool:
    """Whether the installed torch has a fused Adam for float32 parameters on ``device`` (CPU from torch 2.4, CUDA)."""
    try:
        parameter = th.nn.Parameter(th.zeros(1, device=device))
        parameter.grad = th.zeros_like(parameter)
        th.optim.Adam([parameter], fused=True).step()
    except (RuntimeError, TypeError, ValueError):
        return False
    return True


def use_fused_adam(policy: th.nn.Module) -> None:
    """
    Every optimizer of ``policy`` (and of its modules: the actor's, the critic's) that is torch's ``Adam`` as the
    parent built it, with ``fused`` left unset and no step taken, replaced by torch's fused Adam with the same parameter
    groups and settings (learning rate, betas, eps, ...): the same update, computed in a few kernels instead of a loop
    over parameters. Any other optimizer is kept, so that no parent default changes (CrossQ's Adam betas stay
    (0.5, 0.999)); the policy's saved ``optimizer_kwargs`` stay the parent's.
    """
    for module in policy.modules():
        optimizer = getattr(module, "optimizer", None)
        if type(optimizer) is not th.optim.Adam or optimizer.defaults.get("fused") is not None or optimizer.state:
            continue
        groups = [{key: value for key, value in group.items() if key != "fused"} for group in optimizer.param_groups]
        setattr(module, "optimizer", th.optim.Adam(groups, **{**optimizer.defaults, "fused": True}))  # noqa: B010


def _with_deprecated_disagreement(
    operator: str | TraceOperator, operator_kwargs: dict[str, Any] | None, kwargs: dict[str, Any]
) -> dict[str, Any] | None:
    """
    ``operator_kwargs`` with sb3_t4 0.1.0's ``disagreement=`` argument, popped from ``kwargs``, folded in (with a
    ``DeprecationWarning``): for the operators that take it, as ``operator_kwargs["disagreement"]``; dropped for the
    others, as 0.1.0 ignored it there.
    """
    if "disagreement" not in kwargs:
        return operator_kwargs
    disagreement = kwargs.pop("disagreement")
    warnings.warn(
        "disagreement= is deprecated and will be removed in sb3_t4 0.3.0; use operator_kwargs=dict(disagreement=...)",
        DeprecationWarning,
        stacklevel=3,
    )
    if "disagreement" not in (operator_options(operator_class(operator)) or ()) or isinstance(operator, TraceOperator):
        return operator_kwargs
    merged = dict(operator_kwargs or {})
    if merged.setdefault("disagreement", disagreement) != disagreement:
        raise ValueError(
            f"disagreement={disagreement!r} contradicts operator_kwargs['disagreement']={merged['disagreement']!r}"
        )
    return merged


def _check_chunk_length(chunk_length: Any) -> int:
    if not isinstance(chunk_length, (int, np.integer)) or isinstance(chunk_length, bool) or chunk_length < 1:
        raise ValueError(f"chunk_length must be an integer >= 1, got {chunk_length!r}")
    return int(chunk_length)


def multistep_signature(backbone: type) -> inspect.Signature:
    """
    The signature of a multi-step class (its ``__signature__``): its backbone's ``__init__`` arguments (``SAC``'s,
    ...), then the keyword-only trace arguments, then ``_init_setup_model`` (what ``help()`` and
    ``inspect.signature`` show).
    """
    # mypy reads ``__init__`` of a ``type[...]`` as an instance's; ``backbone`` is the class itself
    parameters = list(inspect.signature(backbone.__init__).parameters.values())[1:]  # type: ignore[misc]  # without self
    setup = [p for p in parameters if p.name == "_init_setup_model"]
    parameters = [p for p in parameters if p.name != "_init_setup_model"]
    keyword = inspect.Parameter.KEYWORD_ONLY
    parameters += [
        inspect.Parameter(name, keyword, default=default, annotation=hint) for name, default, hint in TRACE_ARGUMENTS
    ]
    parameters += [p.replace(kind=keyword) for p in setup]
    return inspect.Signature(parameters)
