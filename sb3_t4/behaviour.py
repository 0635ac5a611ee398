"""Deprecated module path, kept for one release: use ``sb3_t4.densities``."""

import warnings

from sb3_t4.densities import *  # noqa: F403
from sb3_t4.densities import __all__  # noqa: F401

warnings.warn("sb3_t4.behaviour is deprecated; import from sb3_t4.densities instead", DeprecationWarning, stacklevel=2)
