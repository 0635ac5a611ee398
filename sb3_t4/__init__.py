"""
sb3_t4: T4 (Time To Truncate Trajectory) and multi-step trace operators for Stable-Baselines3.

The names below are imported on first use, so that ``import sb3_t4.tabular`` (numpy and the operators) or
``sb3_t4.experiments``' drivers do not load the algorithms and Stable-Baselines3.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

from sb3_t4.version import __version__

if TYPE_CHECKING:
    from sb3_t4.algorithms import DQNMultiStep, QRDQNMultiStep, SACMultiStep, TD3MultiStep, TQCMultiStep
    from sb3_t4.buffers import DictObs, SequenceDictReplayBuffer, SequenceReplayBuffer, SequenceSamples
    from sb3_t4.operators import OPERATORS, TraceOperator, make_operator, register_operator

#: Public name -> the module that defines it.
_HOMES = {
    "DQNMultiStep": "sb3_t4.algorithms",
    "QRDQNMultiStep": "sb3_t4.algorithms",  # sb3-contrib, an optional dependency
    "SACMultiStep": "sb3_t4.algorithms",
    "TD3MultiStep": "sb3_t4.algorithms",
    "TQCMultiStep": "sb3_t4.algorithms",  # sb3-contrib, an optional dependency
    "DictObs": "sb3_t4.buffers",
    "SequenceDictReplayBuffer": "sb3_t4.buffers",
    "SequenceReplayBuffer": "sb3_t4.buffers",
    "SequenceSamples": "sb3_t4.buffers",
    "OPERATORS": "sb3_t4.operators",
    "TraceOperator": "sb3_t4.operators",
    "make_operator": "sb3_t4.operators",
    "register_operator": "sb3_t4.operators",
}

__all__ = [
    "OPERATORS",
    "DQNMultiStep",
    "DictObs",
    "QRDQNMultiStep",
    "SACMultiStep",
    "SequenceDictReplayBuffer",
    "SequenceReplayBuffer",
    "SequenceSamples",
    "TD3MultiStep",
    "TQCMultiStep",
    "TraceOperator",
    "__version__",
    "make_operator",
    "register_operator",
]


def __getattr__(name: str) -> Any:
    if name not in _HOMES:
        raise AttributeError(f"module 'sb3_t4' has no attribute {name!r}")
    value = getattr(importlib.import_module(_HOMES[name]), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted({*globals(), *_HOMES})
