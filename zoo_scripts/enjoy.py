"""
RL Zoo's ``enjoy`` with sb3_t4's algorithms registered explicitly (no import hook needed).

Same arguments as ``python -m rl_zoo3.enjoy``, for instance::

    python zoo_scripts/enjoy.py --algo sac_t4 --env Walker2d-v5 -f logs/ --no-render
"""

import sb3_t4.zoo

sb3_t4.zoo.register()

from rl_zoo3.enjoy import enjoy  # noqa: E402  (after register(), which must run first)

if __name__ == "__main__":
    enjoy()
