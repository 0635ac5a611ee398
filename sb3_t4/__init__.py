"""
sb3_t4: T4 (Time To Truncate Trajectory) and multi-step trace operators for Stable-Baselines3.

The names below are imported on first use, so that ``import sb3_t4.tabular`` (numpy and the operators) or
``sb3_t4.experiments``' drivers do not load the algorithms and Stable-Baselines3. The backbone classes
(``SACMultiStep``, ...) are those of the backbone registry, :data:`sb3_t4.algorithms.backbones.BACKBONES`.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

from sb3_t4.version import __version__ as __version__

if TYPE_CHECKING:  # (explicit re-exports: the names are read through __getattr__)
    from sb3_t4.buffers import DictObs as DictObs
    from sb3_t4.buffers import SequenceDictReplayBuffer as SequenceDictReplayBuffer
    from sb3_t4.buffers import SequenceReplayBuffer as SequenceReplayBuffer
    from sb3_t4.buffers import SequenceSamples as SequenceSamples
    from sb3_t4.operators import OPERATORS as OPERATORS
    from sb3_t4.operators import TraceOperator as TraceOperator
    from sb3_t4.operators import make_operator as make_operator
    from sb3_t4.operators import register_operator as register_operator

#: Public name -> the module that defines it, beside the backbone classes (:func:`_homes` adds those).
_HOMES = {
    "DictObs": "sb3_t4.buffers",
    "SequenceDictReplayBuffer": "sb3_t4.buffers",
    "SequenceReplayBuffer": "sb3_t4.buffers",
    "SequenceSamples": "sb3_t4.buffers",
    "OPERATORS": "sb3_t4.operators",
    "TraceOperator": "sb3_t4.operators",
    "make_operator": "sb3_t4.operators",
    "register_operator": "sb3_t4.operators",
}


def _homes() -> dict[str, str]:
    """Every public name -> its module: :data:`_HOMES` and each backbone class of the registry (``sb3_t4.algorithms``)."""
    from sb3_t4.algorithms.backbones import BACKBONES

    return {**_HOMES, **{row.class_name: "sb3_t4.algorithms" for row in BACKBONES.values()}}


def __getattr__(name: str) -> Any:
    if name == "__all__":  # (derived from the registry, like the names it lists: read on `from sb3_t4 import *`)
        value: Any = sorted({*_homes(), "__version__"})
    else:
        homes = _HOMES if name in _HOMES else _homes()
        if name not in homes:
            raise AttributeError(f"module 'sb3_t4' has no attribute {name!r}")
        value = getattr(importlib.import_module(homes[name]), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted({*globals(), *_homes()})
