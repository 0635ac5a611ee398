"""
Behaviour segments on a finite MDP, laid out as ``sb3_t4.operators`` expects them
(docs/operators.md section 1), and the sampled targets of those operators.

The targets are computed by the very operator classes the deep agents use; only the
inputs (``next_values``, ``q_taken``, log-probabilities) come from tables here.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch as th

from sb3_t4.operators import TraceOperator
from sb3_t4.tabular.mdp import FiniteMDP, check_policy

__all__ = ["Segments", "operator_inputs", "sample_segments", "sampled_targets"]


@dataclass(eq=False)
class Segments:
    """
    A batch of behaviour segments (arrays of shape ``[B, K]``).

    ``states``/``actions``: ``s_i``, ``a_i``; ``outcomes``: index of ``s_{i+1}`` among the MDP's outcomes
    (``>= S`` for a terminal outcome); ``rewards``: ``r_i``; ``terminations``: 1 where ``s_{i+1}`` is terminal;
    ``mask``: 1 while the transition belongs to the segment (the prefix before the episode end). Entries
    where ``mask = 0`` hold arbitrary values (``-1`` indices, NaN rewards).
    """

    states: np.ndarray
    actions: np.ndarray
    outcomes: np.ndarray
    rewards: np.ndarray
    terminations: np.ndarray
    mask: np.ndarray

    def truncated(self, length: int) -> Segments:
        """The first ``length`` transitions of every segment (a segment of cap ``length``)."""
        return Segments(
            *(getattr(self, f)[:, :length] for f in ("states", "actions", "outcomes", "rewards", "terminations", "mask"))
        )


def sample_segments(
    mdp: FiniteMDP,
    behaviour: np.ndarray,
    states: np.ndarray,
    actions: np.ndarray,
    length: int,
    rng: np.random.Generator,
) -> Segments:
    """
    Sample segments that start at the pairs ``(states[b], actions[b])`` and follow the behaviour policy.

    :param behaviour: ``[S, A]`` policy choosing ``a_1, a_2, ...``
    :param states: ``[B]`` start states ``s_0``
    :param actions: ``[B]`` start actions ``a_0``
    :param length: cap ``K``
    :param rng: numpy generator
    """
    behaviour = check_policy(behaviour, mdp, "behaviour")
    batch = len(states)
    n_states = mdp.n_states
    cum_outcomes = np.cumsum(mdp.transitions, axis=-1)
    cum_actions = np.cumsum(behaviour, axis=-1)
    shape = (batch, length)
    out = Segments(
        states=np.full(shape, -1, dtype=np.int64),
        actions=np.full(shape, -1, dtype=np.int64),
        outcomes=np.full(shape, -1, dtype=np.int64),
        rewards=np.full(shape, np.nan),
        terminations=np.zeros(shape),
        mask=np.zeros(shape),
    )
    s = np.asarray(states, dtype=np.int64).copy()
    a = np.asarray(actions, dtype=np.int64).copy()
    alive = np.ones(batch, dtype=bool)
    n_outcomes = mdp.transitions.shape[-1]
    for i in range(length):
        idx = np.flatnonzero(alive)
        if idx.size == 0:
            break
        if i > 0:
            u = rng.random(idx.size)
            a[idx] = np.minimum((cum_actions[s[idx]] < u[:, None]).sum(axis=1), mdp.n_actions - 1)
        u = rng.random(idx.size)
        nxt = np.minimum((cum_outcomes[s[idx], a[idx]] < u[:, None]).sum(axis=1), n_outcomes - 1)
        out.states[idx, i] = s[idx]
        out.actions[idx, i] = a[idx]
        out.outcomes[idx, i] = nxt
        out.rewards[idx, i] = mdp.rewards[s[idx], a[idx], nxt]
        out.terminations[idx, i] = (nxt >= n_states).astype(np.float64)
        out.mask[idx, i] = 1.0
        ended = nxt >= n_states
        s[idx[~ended]] = nxt[~ended]
        alive[idx[ended]] = False
    return out


def operator_inputs(
    segments: Segments,
    q: np.ndarray,
    behaviour: np.ndarray,
    target: np.ndarray,
    dtype: th.dtype = th.float64,
) -> dict[str, th.Tensor]:
    """
    The ``[B, K]`` tensors of docs/operators.md section 2 for a tabular ``Q``.

    ``next_values = sum_a pi(a|s_{i+1}) Q(s_{i+1}, a)`` (0 after a terminal outcome), ``q_taken = Q(s_j, a_j)``,
    ``log_pi``/``log_mu`` the log-probabilities of the stored action (``-inf`` where the probability is 0).
    Masked entries are NaN, which the operators must ignore.

    :param q: ``[S, A]`` current action values
    """
    n_states = q.shape[0]
    valid = segments.mask > 0
    values = (np.asarray(target) * q).sum(axis=1)
    values_ext = np.concatenate([values, np.zeros(1)])
    nxt = np.where(segments.outcomes < n_states, segments.outcomes, n_states)
    nxt = np.where(valid, nxt, n_states)
    s = np.where(valid, segments.states, 0)
    a = np.where(valid, segments.actions, 0)
    with np.errstate(divide="ignore"):
        log_pi = np.log(np.asarray(target)[s, a])
        log_mu = np.log(np.asarray(behaviour)[s, a])

    def tensor(x: np.ndarray) -> th.Tensor:
        return th.as_tensor(np.where(valid, x, np.nan), dtype=dtype)

    return {
        "rewards": tensor(segments.rewards),
        "terminations": th.as_tensor(segments.terminations, dtype=dtype),
        "mask": th.as_tensor(segments.mask, dtype=dtype),
        "next_values": tensor(values_ext[nxt]),
        "q_taken": tensor(q[s, a]),
        "log_pi": tensor(log_pi),
        "log_mu": tensor(log_mu),
    }


def sampled_targets(
    operator: TraceOperator, inputs: dict[str, th.Tensor], generator: th.Generator | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """
    Targets and effective lengths of ``operator`` on the inputs of :func:`operator_inputs`.

    :return: ``[B]`` targets and ``[B]`` lengths, as numpy arrays
    """
    result = operator.compute(**inputs, generator=generator)
    return result.targets.numpy(), result.lengths.numpy()
