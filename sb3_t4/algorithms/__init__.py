"""
The SB3 adapters: one module per backbone, each holding its class, its ``train`` and its whole critic target;
:mod:`~sb3_t4.algorithms.backbones` lists them, one row each.

``base`` holds what every backbone shares (the trace arguments, ``log beta`` of the executed actions, persistence),
``continuous`` and ``discrete`` the behaviour densities of each action space, and ``rows`` the row dialect the targets
are written in. Every name below is imported on first use, so that importing this package (for its registry) loads
neither Stable-Baselines3 nor sb3-contrib.
"""

from __future__ import annotations

import importlib
from typing import Any

from sb3_t4.algorithms.backbones import BACKBONES

#: The shared layer: public name -> the module that defines it (the backbone classes come from the registry).
_SHARED = {
    "MultiStepMixin": "sb3_t4.algorithms.base",
    "ContinuousMultiStepMixin": "sb3_t4.algorithms.continuous",
    "SoftActorMixin": "sb3_t4.algorithms.continuous",
    "DiscreteMultiStepMixin": "sb3_t4.algorithms.discrete",
}

__all__ = sorted([*_SHARED, *(row.class_name for row in BACKBONES.values())])


def __getattr__(name: str) -> Any:
    if name in _SHARED:
        return getattr(importlib.import_module(_SHARED[name]), name)
    for row in BACKBONES.values():
        if row.class_name == name:
            return row.load()
    raise AttributeError(f"module 'sb3_t4.algorithms' has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted({*globals(), *__all__})
