"""sb3_t4: T4 (Time To Truncate Trajectory) and multi-step trace operators for Stable-Baselines3."""

from typing import Any

from sb3_t4.algorithms import DQNMultiStep, SACMultiStep, TD3MultiStep
from sb3_t4.buffers import DictObs, SequenceDictReplayBuffer, SequenceReplayBuffer, SequenceSamples
from sb3_t4.operators import OPERATORS, TraceOperator, make_operator, register_operator
from sb3_t4.version import __version__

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
    "TraceOperator",
    "__version__",
    "make_operator",
    "register_operator",
]


def __getattr__(name: str) -> Any:
    # QR-DQN lives in sb3-contrib, an optional dependency: import it on first use only
    if name == "QRDQNMultiStep":
        from sb3_t4 import algorithms

        return algorithms.QRDQNMultiStep
    raise AttributeError(f"module 'sb3_t4' has no attribute {name!r}")
