"""Deprecated module path, kept for one release: use ``sb3_t4.algorithms.sac``."""

import warnings

from sb3_t4.algorithms.sac import *  # noqa: F403
from sb3_t4.algorithms.sac import __all__  # noqa: F401

warnings.warn(
    "sb3_t4.sac_multistep is deprecated; import from sb3_t4.algorithms.sac instead", DeprecationWarning, stacklevel=2
)
