"""Deprecated module path, kept for one release: use ``sb3_t4.algorithms.td3``."""

import warnings

from sb3_t4.algorithms.td3 import *  # noqa: F403
from sb3_t4.algorithms.td3 import __all__  # noqa: F401

warnings.warn(
    "sb3_t4.td3_multistep is deprecated; import from sb3_t4.algorithms.td3 instead", DeprecationWarning, stacklevel=2
)
