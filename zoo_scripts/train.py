"""
RL Zoo's ``train`` with sb3_t4's algorithms registered explicitly (no import hook needed).

Same arguments as ``python -m rl_zoo3.train``, for instance::

    python zoo_scripts/train.py --algo sac_t4 --env Walker2d-v5
    python zoo_scripts/train.py --algo sac_t4 --env Pendulum-v1 -optimize --n-trials 4 -n 2000

Use it where the hook is off (``SB3_T4_NO_ZOO_HOOK=1``, ``python -S``) or unwanted.
"""

import sb3_t4.zoo

sb3_t4.zoo.register()

from rl_zoo3.train import train  # noqa: E402  (after register(), which must run first)

if __name__ == "__main__":
    train()
