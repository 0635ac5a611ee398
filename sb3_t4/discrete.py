"""Deprecated module path, kept for one release: use ``sb3_t4.algorithms.discrete``."""

import warnings

from sb3_t4.algorithms.discrete import *  # noqa: F403
from sb3_t4.algorithms.discrete import __all__  # noqa: F401

warnings.warn(
    "sb3_t4.discrete is deprecated; import from sb3_t4.algorithms.discrete instead", DeprecationWarning, stacklevel=2
)
