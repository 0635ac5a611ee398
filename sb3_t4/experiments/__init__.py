"""
Experiments: a benchmark runner over RL Zoo (local processes, Ray tasks or Slurm job arrays: :mod:`.backends`),
presets (``quick``, ``ablation``, ``hopper``, ``hopper-ablation``, ``sparse``, ``sparse-catch``, ``walker``, ``paper``) priced
from finished runs (:mod:`.cost`), distributed Optuna tuning (:mod:`.tune`), the next-state discrepancy of the paper's
Figure 5 (:mod:`.discrepancy`) and the analysis (:mod:`.analysis`: learning curves against steps and wall-clock time,
IQM of normalised scores with stratified-bootstrap CIs, AUC, early budgets, probability of improvement, T4's
truncation length and disagreement, the cap-length ablation, wall times) written as a Markdown report, CSVs and PNGs.

Command line: ``python -m sb3_t4.experiments run|analyze|list|tune|discrepancy`` (see
:mod:`sb3_t4.experiments.__main__`).
Nothing here is imported by the algorithms.
"""

from sb3_t4.experiments.presets import PRESETS, EnvBudget, Preset, Variant, get_preset

__all__ = ["PRESETS", "EnvBudget", "Preset", "Variant", "get_preset"]
