"""
RL Zoo's ``rl_zoo3.callbacks.ParallelTrainCallback`` for sb3_t4's algorithms.

The callback trains a copy of the model in a thread while the model collects experience. The zoo builds that copy
with the first of ``SAC``/``TQC`` the model is an instance of, so for ``SACMultiStep`` SB3's plain ``SAC.train``
would run on the segments of a :class:`~sb3_t4.SequenceReplayBuffer` and fail inside the daemon thread (the run
then ends normally without a single gradient step), and the zoo refuses every other class.

:func:`patch_parallel_train_callback` makes the callback, for sb3_t4's models only:

- build the training copy with the model's own class, so that it trains with the multi-step target and logs
  ``train/trace_length`` (and the rest) to the model's logger; the copy also normalises its samples with the model's
  ``VecNormalize``, if any, and is saved (the zoo saves the copy) with the model's step counter, last observation and
  action noise;
- accept the backbones whose registry row says ``parallel_training`` (SAC, TD3, TQC: their target networks and delayed
  updates live in ``train``, which runs on the copy);
- end cleanly when the run stops before ``learning_starts`` (the zoo's callback then fails on the thread it never
  started);
- refuse the others (DQN, QR-DQN) at the start of ``learn`` with a ``ValueError``: their target network is updated in
  ``_on_step`` of the collecting model, whose weights the callback overwrites with the copy's, so the copy's target
  network would never move.

Other models keep the zoo's behaviour.
"""

from __future__ import annotations

import functools
import io
from copy import deepcopy
from typing import Any

from sb3_t4.algorithms.backbones import BACKBONES, backbone_of
from sb3_t4.algorithms.base import MultiStepMixin

__all__ = ["check_parallel_training", "patch_parallel_train_callback"]

_PATCHED = "_sb3_t4_zoo_patch"

#: What the collecting model updates and the training copy never sees, given to the copy before it is saved.
_COLLECTION_STATE = (
    "num_timesteps",
    "_episode_num",
    "_last_obs",
    "_last_episode_starts",
    "_last_original_obs",
    "action_noise",
    "action_space",
    "ep_info_buffer",
    "ep_success_buffer",
)


def check_parallel_training(model: MultiStepMixin) -> None:
    """Raise a ``ValueError`` unless ``model`` can train in the callback's thread (its row's ``parallel_training``)."""
    row = backbone_of(type(model))
    if row is None or not row.parallel_training:
        supported = ", ".join(row.label for row in BACKBONES.values() if row.parallel_training)
        raise ValueError(
            f"ParallelTrainCallback does not support {type(model).__name__}: its target network is updated in "
            "_on_step of the collecting model, which the callback overwrites with the weights of the copy it trains, "
            f"so the target network would never be updated; remove the callback (it supports the {supported} "
            "backbones)"
        )


def _init_callback(self: Any) -> None:
    """The zoo's ``_init_callback``, with the model's own class for the training copy."""
    model = self.model
    check_parallel_training(model)
    saved = io.BytesIO()
    model.save(saved)
    saved.seek(0)
    self.model_class = type(model)
    self._model = self.model_class.load(saved, device=model.device)
    self._model._vec_normalize_env = model._vec_normalize_env
    self.batch_size = self._model.batch_size
    self._model.set_logger(model.logger)

    @functools.wraps(model.train)
    def no_train(*args: Any, **kwargs: Any) -> None:
        return None

    @functools.wraps(model.save)
    def save_trained(*args: Any, **kwargs: Any) -> None:
        # The copy has the trained weights; the collection state is the model's (the zoo saves the copy as it is)
        for name in _COLLECTION_STATE:
            if hasattr(model, name):
                setattr(self._model, name, getattr(model, name))
        return self._model.save(*args, **kwargs)

    model.train = no_train
    model.save = save_trained


def _on_rollout_end(self: Any) -> None:
    """The zoo's ``_on_rollout_end`` (hand the buffer to the copy, take its weights, start training), for any backbone."""
    if self._model_ready:
        self._model.replay_buffer = deepcopy(self.model.replay_buffer)
        self.model.set_parameters(deepcopy(self._model.get_parameters()))
        self.model._create_aliases()
        if self.num_timesteps >= self._model.learning_starts:
            self.train()


def _on_training_end(self: Any) -> None:
    """The zoo's ``_on_training_end`` (wait for the training thread), also for a run that never started one (it ended
    before ``learning_starts``): the zoo's reads ``self.process``, which only its first update sets."""
    process = getattr(self, "process", None)
    if process is not None:
        if self.verbose > 0:
            print("Waiting for training thread to terminate")
        process.join()


def _dispatch(original: Any, replacement: Any) -> Any:
    @functools.wraps(original)
    def method(self: Any) -> None:
        if isinstance(self.model, MultiStepMixin):
            return replacement(self)
        return original(self)

    setattr(method, _PATCHED, True)
    return method


def patch_parallel_train_callback(callback_class: type) -> None:
    """
    Route ``_init_callback``, ``_on_rollout_end`` and ``_on_training_end`` of ``callback_class`` (the zoo's
    ``ParallelTrainCallback``) to the versions above when the model is one of sb3_t4's; each patch is applied once.
    """
    patches = (
        ("_init_callback", _init_callback),
        ("_on_rollout_end", _on_rollout_end),
        ("_on_training_end", _on_training_end),
    )
    for name, replacement in patches:
        original = getattr(callback_class, name)
        if not getattr(original, _PATCHED, False):
            setattr(callback_class, name, _dispatch(original, replacement))
