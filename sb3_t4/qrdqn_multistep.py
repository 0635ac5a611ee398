"""Deprecated module path, kept for one release: use ``sb3_t4.algorithms.qrdqn``."""

import warnings

from sb3_t4.algorithms.qrdqn import *  # noqa: F403
from sb3_t4.algorithms.qrdqn import __all__  # noqa: F401

warnings.warn(
    "sb3_t4.qrdqn_multistep is deprecated; import from sb3_t4.algorithms.qrdqn instead", DeprecationWarning, stacklevel=2
)
