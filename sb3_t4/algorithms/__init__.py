"""
The SB3 adapters: SAC, TD3, DQN, QR-DQN and TQC whose critic target is a trace operator.

``base`` holds what every backbone shares, ``continuous`` and ``discrete`` the action-space parts, and one module per
algorithm the backbone itself (its ``__init__`` forwarding every SB3 argument, its densities and its ``train``).
"""

import importlib
from typing import Any

from sb3_t4.algorithms.base import MultiStepMixin
from sb3_t4.algorithms.continuous import ContinuousMultiStepMixin
from sb3_t4.algorithms.discrete import DiscreteMultiStepMixin
from sb3_t4.algorithms.dqn import DQNMultiStep
from sb3_t4.algorithms.sac import SACMultiStep
from sb3_t4.algorithms.td3 import TD3MultiStep

__all__ = [
    "ContinuousMultiStepMixin",
    "DQNMultiStep",
    "DiscreteMultiStepMixin",
    "MultiStepMixin",
    "QRDQNMultiStep",
    "SACMultiStep",
    "TD3MultiStep",
    "TQCMultiStep",
]


#: The backbones that live in sb3-contrib, an optional dependency: name -> module, imported on first use only
_CONTRIB = {"QRDQNMultiStep": "sb3_t4.algorithms.qrdqn", "TQCMultiStep": "sb3_t4.algorithms.tqc"}


def __getattr__(name: str) -> Any:
    if name in _CONTRIB:
        try:
            module = importlib.import_module(_CONTRIB[name])
        except ImportError as error:  # pragma: no cover - depends on the environment
            raise ImportError(f"{name} needs sb3-contrib: pip install 'sb3_t4[contrib]'") from error
        return getattr(module, name)
    raise AttributeError(f"module 'sb3_t4.algorithms' has no attribute {name!r}")
