"""Deprecated module path, kept for one release: see ``sb3_t4.algorithms.base``, ``sb3_t4.algorithms.continuous``."""

import warnings

from sb3_t4.algorithms.base import MultiStepMixin, scatter_rows, successor_to_step
from sb3_t4.algorithms.continuous import ContinuousMultiStepMixin, check_behaviour_noise
from sb3_t4.operators import operator_class

__all__ = [
    "ContinuousMultiStepMixin",
    "MultiStepMixin",
    "check_behaviour_noise",
    "operator_class",
    "scatter_rows",
    "successor_to_step",
]

warnings.warn(
    "sb3_t4.common is deprecated; import from sb3_t4.algorithms.base, sb3_t4.algorithms.continuous or sb3_t4.operators",
    DeprecationWarning,
    stacklevel=2,
)
