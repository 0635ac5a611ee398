"""Deprecated module path, kept for one release: use ``sb3_t4.algorithms.dqn``."""

import warnings

from sb3_t4.algorithms.dqn import *  # noqa: F403
from sb3_t4.algorithms.dqn import __all__  # noqa: F401

warnings.warn(
    "sb3_t4.dqn_multistep is deprecated; import from sb3_t4.algorithms.dqn instead", DeprecationWarning, stacklevel=2
)
