"""
Tabular theory lab: finite MDPs, the Section 4 diagnostics of the paper, exact expected
multi-step operators and a sampled policy-evaluation experiment.

Run ``python -m sb3_t4.tabular --help`` for the command that writes the figures, CSVs and
Markdown summary.
"""

from sb3_t4.tabular.diagnostics import (
    CoupledChains,
    action_tv,
    disagreement_probabilities,
    expected_disagreement,
    expected_truncation_length,
    lemma2_constants,
    lemma2_rhs,
    mixing_time,
    overlap_matrix,
    state_kernel,
    state_tv,
    stationary_distribution,
    total_variation,
    tv_to_stationary,
)
from sb3_t4.tabular.mdp import (
    FiniteMDP,
    check_gamma,
    check_policy,
    epsilon_greedy_policy,
    from_toy_text,
    greedy_policy,
    make_policy,
    policy_matrix,
    q_pi,
    random_mdp,
    softmax_policy,
    uniform_policy,
    v_pi,
    value_iteration,
)
from sb3_t4.tabular.operators import (
    EXACT_OPERATORS,
    ExpectedOperator,
    expected_operator,
    max_disagreement,
    retrace_coefficients,
    theorem1_bound,
)
from sb3_t4.tabular.sampling import Segments, operator_inputs, sample_segments, sampled_targets

__all__ = [
    "EXACT_OPERATORS",
    "CoupledChains",
    "ExpectedOperator",
    "FiniteMDP",
    "Segments",
    "action_tv",
    "check_gamma",
    "check_policy",
    "disagreement_probabilities",
    "epsilon_greedy_policy",
    "expected_disagreement",
    "expected_operator",
    "expected_truncation_length",
    "from_toy_text",
    "greedy_policy",
    "lemma2_constants",
    "lemma2_rhs",
    "make_policy",
    "max_disagreement",
    "mixing_time",
    "operator_inputs",
    "overlap_matrix",
    "policy_matrix",
    "q_pi",
    "random_mdp",
    "retrace_coefficients",
    "sample_segments",
    "sampled_targets",
    "softmax_policy",
    "state_kernel",
    "state_tv",
    "stationary_distribution",
    "theorem1_bound",
    "total_variation",
    "tv_to_stationary",
    "uniform_policy",
    "v_pi",
    "value_iteration",
]
