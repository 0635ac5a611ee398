"""
Tabular theory lab: finite MDPs, the Section 4 diagnostics of the paper, exact expected
multi-step operators and a sampled policy-evaluation experiment.

Run ``python -m sb3_t4.tabular --help`` for the command that writes the figures, CSVs and
Markdown summary.
"""

from sb3_t4.tabular import diagnostics, mdp, operators, sampling
from sb3_t4.tabular.diagnostics import *  # noqa: F403
from sb3_t4.tabular.mdp import *  # noqa: F403
from sb3_t4.tabular.operators import *  # noqa: F403
from sb3_t4.tabular.sampling import *  # noqa: F403

__all__ = sorted({*diagnostics.__all__, *mdp.__all__, *operators.__all__, *sampling.__all__})
