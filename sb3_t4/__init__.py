"""sb3_t4: T4 (Time To Truncate Trajectory) and multi-step trace operators for Stable-Baselines3."""

from sb3_t4.buffers import SequenceReplayBuffer, SequenceSamples
from sb3_t4.operators import OPERATORS, TraceOperator, make_operator, register_operator
from sb3_t4.sac_multistep import SACMultiStep
from sb3_t4.td3_multistep import TD3MultiStep
from sb3_t4.version import __version__

__all__ = [
    "OPERATORS",
    "SACMultiStep",
    "SequenceReplayBuffer",
    "SequenceSamples",
    "TD3MultiStep",
    "TraceOperator",
    "__version__",
    "make_operator",
    "register_operator",
]
