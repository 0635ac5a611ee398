"""
Experiments: a benchmark runner over RL Zoo, presets (``quick``, ``ablation``, ``paper``) and the analysis
(learning curves, IQM of normalised scores with stratified-bootstrap CIs, AUC, early budgets, probability of
improvement, T4's truncation length, the cap-length ablation) written as a Markdown report, CSVs and PNGs.

Command line: ``python -m sb3_t4.experiments run|analyze|list`` (see :mod:`sb3_t4.experiments.__main__`).
Nothing here is imported by the algorithms.
"""

from sb3_t4.experiments.presets import PRESETS, EnvBudget, Preset, Variant, get_preset

__all__ = ["PRESETS", "EnvBudget", "Preset", "Variant", "get_preset"]
