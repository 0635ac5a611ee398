"""
Tests of the trace operators against the contract ``docs/operators.md`` (sections 1-6).

Expected values come from an independent plain-Python reference (loops over segments and
steps with Python floats, written from sections 3-5 of the contract), from the closed forms
of section 3, or from hand computation; never from running ``sb3_t4.operators`` itself.
"""

from __future__ import annotations

import math

import pytest
import torch as th

from sb3_t4.operators import (
    OPERATORS,
    T4,
    NStep,
    Retrace,
    TraceOperator,
    Traces,
    disagreement_probability,
    discount_horizon,
    effective_lengths,
    later_valid,
    make_operator,
    nstep_return,
    nstep_return_from_last,
    register_operator,
    valid_lengths,
)

NAN = float("nan")
INF = float("inf")
BUILTIN = ("one_step", "nstep", "pql", "retrace", "t4")
ALL_INPUTS = {"rewards", "terminations", "mask", "next_values", "q_taken", "log_pi", "log_mu"}
# (registry name, disagreement) pairs: every operator, T4 with both proxies.
OPERATOR_VARIANTS = [
    ("one_step", None),
    ("nstep", None),
    ("pql", None),
    ("retrace", None),
    ("t4", "paper"),
    ("t4", "coupling"),
]
VARIANT_IDS = ["one_step", "nstep", "pql", "retrace", "t4-paper", "t4-coupling"]


# --------------------------------------------------------------------------------------
# Plain-Python reference (docs/operators.md sections 3, 4 and 5)
# --------------------------------------------------------------------------------------


def ref_horizon(gamma: float) -> float:
    """Section 4: H = ceil(1/(1-gamma) - 1e-9), infinite for gamma = 1."""
    if gamma == 1.0:
        return math.inf
    return math.ceil(1.0 / (1.0 - gamma) - 1e-9)


def ref_valid_length(mask_row: list[float]) -> int:
    """Section 3: L = the number of leading ones of the mask."""
    length = 0
    for m in mask_row:
        if m != 1.0:
            break
        length += 1
    return length


def ref_ratio(log_pi: float, log_mu: float) -> float:
    """min(1, pi/mu) in log space; the same infinity on both sides gives 1 (section 2)."""
    if log_pi == log_mu:
        return 1.0
    return math.exp(min(0.0, log_pi - log_mu))


def ref_disagreement(kind: str, log_pi: float, log_mu: float) -> float:
    """Section 4: paper proxy (Eq. 16) or coupling proxy."""
    if kind == "paper":
        return min(1.0, max(0.0, 1.0 - min(math.exp(log_mu), math.exp(log_pi))))
    assert kind == "coupling"
    return 1.0 - ref_ratio(log_pi, log_mu)


def ref_recursion(name, gamma, lam, r, term, length, v, q, c) -> float:
    """Section 3, backwards from i = L-1 to 0, reading only what the operator reads."""
    g_next = NAN
    for i in reversed(range(length)):
        cont = i + 1 < length
        if not cont:
            x = v[i]
        elif name == "nstep":
            x = g_next
        elif name == "pql":
            x = (1.0 - lam) * v[i] + lam * g_next
        else:  # retrace, t4 and user-defined Retrace-family operators
            x = v[i] + c[i + 1] * (g_next - q[i + 1])
        g_next = r[i] + gamma * (1.0 - term[i]) * x
    return g_next


def ref_segment(name, gamma, lam, r, term, mask, v, q, log_pi, log_mu, u=None, kind="paper"):
    """
    One segment (Python lists of floats). Returns ``(target, length, traces, p)`` with
    ``traces`` the K coefficients c_j (0 at j = 0 and from L on) and ``p`` T4's
    disagreement probabilities (0 at j = 0 and from L on), None for the other operators.
    """
    horizon_k = len(r)
    if name == "one_step":
        return r[0] + gamma * (1.0 - term[0]) * v[0], 1, [0.0] * horizon_k, None
    length = ref_valid_length(mask)
    c = [0.0] * horizon_k
    p = None
    k_hat = None
    for j in range(1, length):
        if name == "nstep":
            c[j] = 1.0
        elif name == "pql":
            c[j] = lam
        elif name == "retrace":
            c[j] = lam * ref_ratio(log_pi[j], log_mu[j])
    if name == "t4":
        p = [0.0] * horizon_k
        for j in range(1, length):
            p[j] = ref_disagreement(kind, log_pi[j], log_mu[j])
        meet = length  # T: first j >= 1 with A_j = 0, L if none
        for j in range(1, length):
            disagree = u[j] < p[j]  # A_j
            if not disagree:
                meet = j
                break
        k_hat = max(1, min(ref_horizon(gamma), meet, length))
        for j in range(1, k_hat):
            c[j] = lam
    target = ref_recursion(name, gamma, lam, r, term, length, v, q, c)
    # Section 5.
    if name == "nstep":
        eff = length
    elif name == "pql":
        eff = length if lam > 0 else 1
    elif name == "t4":
        eff = k_hat if lam > 0 else 1
    else:
        eff = 1
        for j in range(1, length):
            if c[j] == 0.0:
                break
            eff += 1
    return target, eff, c, p


def ref_batch(name, gamma, lam, batch, kind="paper"):
    """Loop ``ref_segment`` over the batch (tensors -> Python floats)."""
    lists = {k: (t.tolist() if t is not None else None) for k, t in batch.items()}
    out = []
    for b in range(batch["rewards"].shape[0]):

        def row(key, b=b):
            return lists[key][b] if lists.get(key) is not None else None

        out.append(
            ref_segment(
                name,
                gamma,
                lam,
                row("rewards"),
                row("terminations"),
                row("mask"),
                row("next_values"),
                row("q_taken"),
                row("log_pi"),
                row("log_mu"),
                row("uniform"),
                kind,
            )
        )
    targets = [o[0] for o in out]
    lengths = [o[1] for o in out]
    traces = [o[2] for o in out]
    probs = [o[3] for o in out] if name == "t4" else None
    return targets, lengths, traces, probs


# --------------------------------------------------------------------------------------
# Random segments with NaN everywhere an operator must not look
# --------------------------------------------------------------------------------------


def random_segments(batch_size: int, k: int, seed: int, dtype: th.dtype = th.float32) -> dict:
    """
    Random batch following section 1: prefix masks (row 0 has L = 1, rows 1-3 L = K),
    terminations only at the last valid step, log-probabilities with infinities and ties,
    a few high-disagreement rows; NaN in every masked entry and in the unused column 0 of
    ``q_taken``, ``log_pi``, ``log_mu`` and ``uniform``.
    """
    th.manual_seed(seed)
    lengths = th.randint(1, k + 1, (batch_size,))
    lengths[0] = 1
    lengths[1:4] = k
    index = th.arange(k)
    valid = index[None, :] < lengths[:, None]
    last = index[None, :] == (lengths - 1)[:, None]
    mask = valid.to(dtype)
    rewards = th.randn(batch_size, k, dtype=dtype)
    next_values = 2.0 * th.randn(batch_size, k, dtype=dtype)
    q_taken = 2.0 * th.randn(batch_size, k, dtype=dtype)
    terminations = (last & (th.rand(batch_size, k) < 0.35)).to(dtype)
    log_mu = 4.0 * th.rand(batch_size, k, dtype=dtype) - 3.0
    log_pi = log_mu + th.randn(batch_size, k, dtype=dtype)
    # High-disagreement rows (both proxies >= 0.95), including row 2 (L = K).
    high = th.zeros(batch_size, dtype=th.bool)
    high[2::3] = True
    lm_high = -3.0 - 3.0 * th.rand(batch_size, k, dtype=dtype)
    lp_high = lm_high - 3.0 - th.rand(batch_size, k, dtype=dtype)
    log_mu = th.where(high[:, None], lm_high, log_mu)
    log_pi = th.where(high[:, None], lp_high, log_pi)
    # Infinities and ties (section 2), not on row 2.
    special = th.rand(batch_size, k)
    special[2] = 1.0
    log_mu = th.where(special < 0.06, INF, log_mu)
    log_pi = th.where((special >= 0.06) & (special < 0.10), -INF, log_pi)
    log_pi = th.where((special >= 0.10) & (special < 0.14), log_mu, log_pi)
    both_pos = (special >= 0.14) & (special < 0.17)
    both_neg = (special >= 0.17) & (special < 0.20)
    log_mu = th.where(both_pos, INF, th.where(both_neg, -INF, log_mu))
    log_pi = th.where(both_pos, INF, th.where(both_neg, -INF, log_pi))
    # Row 3 (L = K) has a deterministic behaviour in the middle: Retrace stops there.
    if k >= 2:
        log_mu[3, k // 2] = INF
        log_pi[3, k // 2] = -1.0
    uniform = th.rand(batch_size, k, dtype=dtype)
    uniform[2] *= 0.01  # row 2: the chains never meet
    batch = {
        "rewards": rewards,
        "terminations": terminations,
        "mask": mask,
        "next_values": next_values,
        "q_taken": q_taken,
        "log_pi": log_pi,
        "log_mu": log_mu,
        "uniform": uniform,
    }
    for key in ("rewards", "terminations", "next_values", "q_taken", "log_pi", "log_mu", "uniform"):
        batch[key] = th.where(valid, batch[key], th.full_like(batch[key], NAN))
    for key in ("q_taken", "log_pi", "log_mu", "uniform"):
        batch[key][:, 0] = NAN
    batch["_valid"] = valid
    batch["_last"] = last
    return batch


def blind(batch: dict, name: str) -> dict:
    """Write NaN into every input ``name`` does not read (docs/operators.md section 2)."""
    out = {k: v.clone() for k, v in batch.items() if not k.startswith("_")}
    if name == "one_step":
        for key in ("rewards", "terminations", "next_values"):
            out[key][:, 1:] = NAN
        out["mask"] = th.full_like(out["mask"], NAN)
    if name == "nstep":
        out["next_values"] = th.where(batch["_last"], out["next_values"], th.full_like(out["next_values"], NAN))
    if name in ("one_step", "nstep", "pql"):
        for key in ("q_taken", "log_pi", "log_mu"):
            out[key] = th.full_like(out[key], NAN)
    if name != "t4":
        out.pop("uniform")
    return out


def nudge_uniform(batch: dict, kind: str) -> None:
    """Keep every u_j at least 1e-4 away from p_j so that float32 rounding cannot flip A_j."""
    u = batch["uniform"].tolist()
    lp, lm = batch["log_pi"].tolist(), batch["log_mu"].tolist()
    valid = batch["_valid"].tolist()
    for b, row in enumerate(u):
        for j in range(1, len(row)):
            if not valid[b][j]:
                continue
            p = ref_disagreement(kind, lp[b][j], lm[b][j])
            if abs(row[j] - p) < 1e-4:
                row[j] = p + 2e-4 if p < 0.5 else p - 2e-4
    batch["uniform"] = th.tensor(u, dtype=batch["uniform"].dtype)


def run_operator(op: TraceOperator, inputs: dict):
    return op.compute(**inputs)


def assert_matches_reference(name, kind, gamma, lam, batch, rtol, atol):
    inputs = blind(batch, name)
    op = make_operator(name, gamma=gamma, lambda_=lam, disagreement=kind)
    result = run_operator(op, inputs)
    ref_targets, ref_lengths, ref_traces, ref_probs = ref_batch(name, gamma, lam, inputs, kind or "paper")
    dtype = batch["rewards"].dtype
    assert all(math.isfinite(t) for t in ref_targets)  # the reference read nothing it should not
    assert result.targets.dtype == dtype
    assert result.targets.shape == (batch["rewards"].shape[0],)
    th.testing.assert_close(result.targets, th.tensor(ref_targets, dtype=dtype), rtol=rtol, atol=atol)
    assert result.lengths.tolist() == ref_lengths
    th.testing.assert_close(result.coefs, th.tensor(ref_traces, dtype=result.coefs.dtype), rtol=rtol, atol=atol)
    if name == "t4":
        assert result.disagreement_probs is not None
        th.testing.assert_close(
            result.disagreement_probs, th.tensor(ref_probs, dtype=result.disagreement_probs.dtype), rtol=rtol, atol=atol
        )
    else:
        assert result.disagreement_probs is None
    targets, lengths = op.targets(**inputs)
    th.testing.assert_close(targets, result.targets, rtol=0.0, atol=0.0)
    assert th.equal(lengths, result.lengths)
    return ref_lengths


# --------------------------------------------------------------------------------------
# 1. Vectorised == plain-Python reference
# --------------------------------------------------------------------------------------

K_GAMMA = [(1, 0.9), (2, 0.0), (2, 1.0), (5, 0.9), (5, 1.0), (8, 0.0), (8, 0.5), (8, 0.9), (12, 0.9), (12, 1.0)]


@pytest.mark.parametrize("lam", [0.0, 0.7, 1.0])
@pytest.mark.parametrize(("k", "gamma"), K_GAMMA)
@pytest.mark.parametrize(("name", "kind"), OPERATOR_VARIANTS, ids=VARIANT_IDS)
def test_matches_python_reference(name, kind, k, gamma, lam):
    batch = random_segments(24, k, seed=100 * k + int(10 * gamma))
    if name == "t4":
        nudge_uniform(batch, kind)
    ref_lengths = assert_matches_reference(name, kind, gamma, lam, batch, rtol=1e-5, atol=1e-4)
    valid_lengths = batch["_valid"].sum(1).tolist()
    assert 1 in valid_lengths and k in valid_lengths
    # Coverage of the interesting branches of the reference data.
    if name == "t4" and lam > 0 and k > ref_horizon(gamma):
        assert ref_horizon(gamma) in ref_lengths  # the discount horizon truncates (row 2)
    if name == "t4" and lam > 0 and gamma == 1.0:
        assert k in ref_lengths  # row 2: no meeting, K_hat = L = K
    if name == "retrace" and lam > 0 and k >= 2:
        assert any(el < vl for el, vl in zip(ref_lengths, valid_lengths, strict=True))


@pytest.mark.parametrize(("name", "kind"), OPERATOR_VARIANTS, ids=VARIANT_IDS)
def test_float64_inputs(name, kind):
    batch = random_segments(16, 8, seed=7, dtype=th.float64)
    if name == "t4":
        nudge_uniform(batch, kind)
    assert_matches_reference(name, kind, 0.9, 0.7, batch, rtol=1e-12, atol=1e-12)
    result = run_operator(make_operator(name, 0.9, 0.7, disagreement=kind), blind(batch, name))
    assert result.targets.dtype == th.float64
    assert result.lengths.dtype == th.int64
    if name in ("retrace", "t4"):
        assert result.coefs.dtype == th.float64
    if name == "t4":
        assert result.disagreement_probs.dtype == th.float64


@pytest.mark.parametrize("garbage", [NAN, INF, -INF, 1e30])
@pytest.mark.parametrize(("name", "kind"), OPERATOR_VARIANTS, ids=VARIANT_IDS)
def test_masked_entries_never_change_a_result(name, kind, garbage):
    """Masked entries hold anything (section 1), the mask past its first zero included."""
    batch = random_segments(16, 6, seed=11)
    if name == "t4":
        nudge_uniform(batch, kind)
    op = make_operator(name, 0.9, 0.8, disagreement=kind)
    clean = run_operator(op, blind(batch, name))
    dirty_batch = dict(batch)
    invalid = ~batch["_valid"]
    for key in ("rewards", "terminations", "next_values", "q_taken", "log_pi", "log_mu", "uniform"):
        dirty_batch[key] = th.where(invalid, th.full_like(batch[key], garbage), batch[key])
    # L is the number of *leading* ones: ones after the first zero do not extend the segment.
    th.manual_seed(12)
    noise = (th.rand(batch["mask"].shape) < 0.5).to(batch["mask"].dtype)
    after_first_zero = invalid & ~batch["_valid"].roll(1, dims=1)  # index > L: position L stays 0
    after_first_zero[:, 0] = False
    dirty_batch["mask"] = th.where(after_first_zero, noise, batch["mask"])
    assert (dirty_batch["mask"] * invalid).sum() > 0
    assert th.equal(dirty_batch["mask"].cumprod(1).sum(1), batch["mask"].sum(1))
    dirty = run_operator(op, blind(dirty_batch, name))
    th.testing.assert_close(dirty.targets, clean.targets, rtol=0.0, atol=0.0)
    assert th.equal(dirty.lengths, clean.lengths)
    th.testing.assert_close(dirty.coefs, clean.coefs, rtol=0.0, atol=0.0)
    ref_targets, ref_lengths, _, _ = ref_batch(name, 0.9, 0.8, blind(dirty_batch, name), kind or "paper")
    th.testing.assert_close(dirty.targets, th.tensor(ref_targets), rtol=1e-5, atol=1e-4)
    assert dirty.lengths.tolist() == ref_lengths


@pytest.mark.parametrize("name", ["one_step", "nstep", "pql"])
def test_unread_inputs_may_be_none(name):
    batch = random_segments(8, 5, seed=3)
    inputs = blind(batch, name)
    op = make_operator(name, 0.9, 0.7)
    expected = run_operator(op, inputs)
    targets, lengths = op.targets(
        rewards=inputs["rewards"], terminations=inputs["terminations"], mask=inputs["mask"], next_values=inputs["next_values"]
    )
    th.testing.assert_close(targets, expected.targets, rtol=0.0, atol=0.0)
    assert th.equal(lengths, expected.lengths)


def test_outputs_are_detached():
    batch = random_segments(4, 5, seed=5)
    inputs = blind(batch, "retrace")
    inputs["next_values"] = inputs["next_values"].clone().requires_grad_(True)
    result = run_operator(make_operator("retrace", 0.9, 1.0), inputs)
    assert not result.targets.requires_grad
    assert not result.coefs.requires_grad


# --------------------------------------------------------------------------------------
# 2. Closed forms of section 3
# --------------------------------------------------------------------------------------


def segment(values_by_row: list[list[float]], dtype=th.float32) -> th.Tensor:
    return th.tensor(values_by_row, dtype=dtype)


def handmade(k: int, length: int, done: bool, v: list[float], q: list[float] | None = None) -> dict:
    """One segment of reward 1; ``done`` terminates at L-1; a timeout at L-1 is just a shorter mask."""
    mask = [1.0 if i < length else 0.0 for i in range(k)]
    rewards = [1.0 if i < length else NAN for i in range(k)]
    term = [(1.0 if (done and i == length - 1) else 0.0) if i < length else NAN for i in range(k)]
    nv = [v[i] if i < length else NAN for i in range(k)]
    qt = [NAN] + [q[i] if (q is not None and i < length) else NAN for i in range(1, k)]
    return {
        "rewards": segment([rewards]),
        "terminations": segment([term]),
        "mask": segment([mask]),
        "next_values": segment([nv]),
        "q_taken": segment([qt]),
    }


def closed_nstep(gamma, r, term, v, length):
    return sum(gamma**i * r[i] for i in range(length)) + gamma**length * (1.0 - term[length - 1]) * v[length - 1]


def closed_pql(gamma, lam, r, term, v, length):
    total = sum((gamma * lam) ** i * r[i] for i in range(length))
    total += sum((gamma * lam) ** i * gamma * (1.0 - lam) * v[i] for i in range(length - 1))
    return total + gamma**length * lam ** (length - 1) * (1.0 - term[length - 1]) * v[length - 1]


def closed_retrace(gamma, r, term, v, q, c, length, q0=0.0):
    """Eq. (2) truncated at L: Q_0 + sum_t gamma^t (prod_{j<=t} c_j) (r_t + gamma V_t - Q_t), c_L := 0."""
    qq = [q0, *q[1:]]
    total = qq[0]
    prod = 1.0
    for t in range(length):
        if t >= 1:
            prod *= c[t]
        total += gamma**t * prod * (r[t] + gamma * (1.0 - term[t]) * v[t] - qq[t])
    return total


@pytest.mark.parametrize(
    ("length", "done", "expected"),
    [
        # gamma = 0.9, V_i = 10 (i + 1)
        (5, False, 1 + 0.9 + 0.81 + 0.729 + 0.6561 + 0.59049 * 50),  # whole segment, bootstrap V_4
        (3, True, 1 + 0.9 + 0.81),  # done at i = 2: no bootstrap
        (3, False, 1 + 0.9 + 0.81 + 0.729 * 30),  # timeout at i = 2: bootstrap V_2
        (1, False, 1 + 0.9 * 10),
        (1, True, 1.0),
    ],
)
def test_nstep_closed_form_handmade(length, done, expected):
    v = [10.0, 20.0, 30.0, 40.0, 50.0]
    seg = handmade(5, length, done, v)
    seg["next_values"] = th.where(th.arange(5)[None] == length - 1, seg["next_values"], th.full_like(seg["next_values"], NAN))
    for lam in (0.0, 0.5, 1.0):  # nstep ignores lambda_
        targets, lengths = make_operator("nstep", 0.9, lam).targets(**seg)
        assert targets.item() == pytest.approx(expected, rel=1e-6)
        assert lengths.tolist() == [length]


@pytest.mark.parametrize(
    ("length", "done", "expected"),
    [
        # gamma = 0.5, lambda = 0.5, V = [2, 4, 8] (worked by hand from the recursion and the closed form)
        (3, False, 2.3125),
        (3, True, 2.0625),
        (2, False, 2.25),  # timeout at i = 1
        (1, False, 2.0),
    ],
)
def test_pql_closed_form_handmade(length, done, expected):
    seg = handmade(3, length, done, [2.0, 4.0, 8.0])
    targets, lengths = make_operator("pql", 0.5, 0.5).targets(**seg)
    assert targets.item() == pytest.approx(expected, rel=1e-6)
    assert lengths.tolist() == [length]
    r = [1.0] * length
    term = [1.0 if (done and i == length - 1) else 0.0 for i in range(length)]
    assert closed_pql(0.5, 0.5, r, term, [2.0, 4.0, 8.0], length) == pytest.approx(expected, rel=1e-12)


@pytest.mark.parametrize("dtype", [th.float32, th.float64])
def test_nstep_return_from_last_matches_the_reference(dtype):
    """The closed form the algorithms use for nstep, given V at the last valid step only."""
    gamma = 0.93
    inputs = blind(random_segments(64, 6, seed=5, dtype=dtype), "nstep")
    ref_targets, _, _, _ = ref_batch("nstep", gamma, 1.0, inputs)
    lengths = valid_lengths(inputs["mask"])
    last = inputs["next_values"].gather(1, (lengths - 1)[:, None]).squeeze(1)
    found = nstep_return_from_last(inputs["rewards"], inputs["terminations"], lengths, last, gamma)
    assert found.dtype == dtype
    th.testing.assert_close(found, th.tensor(ref_targets, dtype=dtype), rtol=1e-5, atol=1e-4)
    # a termination inside the segment stops the return there (gamma 0.5: 1 + 0.5 * 2), as the recursion does
    rewards, terminations = th.tensor([[1.0, 2.0, 4.0]]), th.tensor([[0.0, 1.0, 0.0]])
    found = nstep_return_from_last(rewards, terminations, th.tensor([3]), th.tensor([100.0]), 0.5)
    general = nstep_return(rewards, terminations, th.ones(1, 3), th.tensor([[NAN, NAN, 100.0]]), 0.5)
    assert found.item() == general.item() == 2.0


def test_retrace_closed_form_handmade():
    # gamma = 0.5, lambda = 1, V = [2, 4, 8], Q = [., 1, 2], pi/mu = [., 0.5, 3] so c = [., 0.5, 1].
    # Eq. (2): Q_0 + (1 + 1 - Q_0) + 0.5 * 0.5 * (1 + 2 - 1) + 0.25 * 0.5 * (1 + 4 - 2) = 2.875
    seg = handmade(3, 3, False, [2.0, 4.0, 8.0], q=[0.0, 1.0, 2.0])
    log_mu = segment([[NAN, 0.3, -1.0]])
    log_pi = log_mu + segment([[NAN, math.log(0.5), math.log(3.0)]])
    result = make_operator("retrace", 0.5, 1.0).compute(**seg, log_pi=log_pi, log_mu=log_mu)
    assert result.targets.item() == pytest.approx(2.875, rel=1e-6)
    assert result.coefs[0].tolist() == pytest.approx([0.0, 0.5, 1.0], rel=1e-6)
    assert result.lengths.tolist() == [3]
    # Done at i = 1 (L = 2): 2 + 0.25 * (1 - 1) = 2.0; with lambda = 0.8: c_1 = 0.4.
    seg = handmade(3, 2, True, [2.0, 4.0, 8.0], q=[0.0, 3.0, 2.0])
    result = make_operator("retrace", 0.5, 0.8).compute(**seg, log_pi=log_pi, log_mu=log_mu)
    assert result.targets.item() == pytest.approx(2.0 + 0.5 * 0.4 * (1.0 - 3.0), rel=1e-6)
    assert result.coefs[0].tolist() == pytest.approx([0.0, 0.4, 0.0], rel=1e-6)


@pytest.mark.parametrize(("name", "kind"), OPERATOR_VARIANTS[1:], ids=VARIANT_IDS[1:])
@pytest.mark.parametrize("lam", [0.0, 0.6, 1.0])
def test_closed_forms_on_random_segments(name, kind, lam):
    gamma = 0.95
    batch = random_segments(24, 8, seed=21)
    if name == "t4":
        nudge_uniform(batch, kind)
    inputs = blind(batch, name)
    result = run_operator(make_operator(name, gamma, lam, disagreement=kind), inputs)
    rows = {k: v.tolist() for k, v in inputs.items()}
    _, _, ref_traces, _ = ref_batch(name, gamma, lam, inputs, kind or "paper")
    expected = []
    for b in range(24):
        length = ref_valid_length(rows["mask"][b])
        r, term, v = rows["rewards"][b], rows["terminations"][b], rows["next_values"][b]
        if name == "nstep":
            expected.append(closed_nstep(gamma, r, term, v, length))
        elif name == "pql":
            expected.append(closed_pql(gamma, lam, r, term, v, length))
        else:  # Eq. (2) for Retrace, Eq. (6) for T4, with the traces of sections 3-4
            expected.append(closed_retrace(gamma, r, term, v, rows["q_taken"][b], ref_traces[b], length, q0=1.5))
    th.testing.assert_close(result.targets, th.tensor(expected), rtol=1e-5, atol=1e-4)


# --------------------------------------------------------------------------------------
# 3. T4's truncation
# --------------------------------------------------------------------------------------


def t4_segment(k, length, p, uniform, kind):
    """A T4 segment whose proxy equals ``p`` (paper: mu = pi = 1 - p; coupling: mu = 1, pi = 1 - p)."""
    seg = handmade(k, length, False, [1.0 + i for i in range(k)], q=[0.5 * i for i in range(k)])
    log_q = [NAN] + [math.log(1.0 - pj) if pj < 1.0 else -INF for pj in p[1:]]
    seg["log_pi"] = segment([log_q])
    seg["log_mu"] = segment([log_q]) if kind == "paper" else segment([[NAN] + [0.0] * (k - 1)])
    seg["uniform"] = segment([[NAN, *uniform[1:]]])
    return seg


P_HALF = [NAN, 0.5, 0.5, 0.5, 0.5]


@pytest.mark.parametrize("kind", ["paper", "coupling"])
@pytest.mark.parametrize(
    ("gamma", "length", "p", "u", "k_hat"),
    [
        (0.9, 5, P_HALF, [NAN, 0.1, 0.2, 0.3, 0.4], 5),  # never meet: K_hat = L
        (0.9, 5, P_HALF, [NAN, 0.9, 0.1, 0.1, 0.1], 1),  # A_1 = 0: one step
        (0.9, 5, P_HALF, [NAN, 0.1, 0.1, 0.8, 0.1], 3),  # A_3 = 0: T = 3
        (0.9, 2, P_HALF, [NAN, 0.1, 0.1, 0.8, 0.1], 2),  # the mask ends first: K_hat = L = 2
        (0.5, 5, P_HALF, [NAN, 0.1, 0.2, 0.3, 0.4], 2),  # H = 2
        (0.75, 5, P_HALF, [NAN, 0.1, 0.2, 0.3, 0.4], 4),  # H = 4
        (0.0, 5, P_HALF, [NAN, 0.1, 0.2, 0.3, 0.4], 1),  # H = 1
        (1.0, 5, [NAN, 0.9, 0.2, 0.9, 0.9], [NAN, 0.5, 0.5, 0.5, 0.5], 2),  # A = 1, 0, 1, 1: T = 2
        (1.0, 5, [NAN, 0.9, 0.6, 0.9, 0.2], [NAN, 0.5, 0.5, 0.5, 0.5], 4),  # A = 1, 1, 1, 0: T = 4
        (1.0, 5, [NAN, 0.0, 0.9, 0.9, 0.9], [NAN, 0.0, 0.0, 0.0, 0.0], 1),  # u = p = 0: A = 0 (strict <)
        (1.0, 5, [NAN, 1.0, 1.0, 1.0, 1.0], [NAN, 0.99, 0.99, 0.99, 0.99], 5),  # p = 1: always continue
    ],
)
def test_t4_handmade_truncation(kind, gamma, length, p, u, k_hat):
    lam = 0.5
    seg = t4_segment(5, length, p, u, kind)
    result = make_operator("t4", gamma, lam, disagreement=kind).compute(**seg)
    assert result.lengths.tolist() == [k_hat]
    expected_traces = [lam if 1 <= j < k_hat else 0.0 for j in range(5)]
    assert result.coefs[0].tolist() == pytest.approx(expected_traces, abs=1e-7)
    expected_p = [p[j] if 1 <= j < length else 0.0 for j in range(5)]
    assert result.disagreement_probs[0].tolist() == pytest.approx(expected_p, abs=1e-6)
    rows = {k: v[0].tolist() for k, v in seg.items()}
    expected = closed_retrace(
        gamma, rows["rewards"], rows["terminations"], rows["next_values"], rows["q_taken"], expected_traces, length
    )
    assert result.targets.item() == pytest.approx(expected, rel=1e-6)


@pytest.mark.parametrize(
    ("gamma", "horizon"),
    [(0.0, 1), (0.5, 2), (0.75, 4), (0.9, 10), (0.99, 100), (0.999, 1000), (1.0, math.inf)],
)
def test_discount_horizon(gamma, horizon):
    assert discount_horizon(gamma) == horizon
    assert make_operator("t4", gamma, 1.0).horizon == horizon


def p_one_inputs(k, batch_size, kind):
    """Inputs whose proxy is exactly 1 everywhere."""
    th.manual_seed(0)
    log_mu = th.randn(batch_size, k)
    if kind == "paper":
        log_mu = th.full((batch_size, k), -INF)  # mu = pi = 0
    log_pi = th.full((batch_size, k), -INF)
    return log_pi, log_mu


@pytest.mark.parametrize("kind", ["paper", "coupling"])
@pytest.mark.parametrize(("gamma", "k"), [(0.9, 12), (0.9, 6), (0.99, 12), (0.99, 150), (1.0, 12), (0.5, 12)])
def test_t4_p_one_gives_min_length_horizon(kind, gamma, k):
    batch_size = 6
    lengths = th.tensor([1, 2, k // 2, k - 1, k, k])[:batch_size].clamp(min=1)
    mask = (th.arange(k)[None] < lengths[:, None]).float()
    log_pi, log_mu = p_one_inputs(k, batch_size, kind)
    th.manual_seed(1)
    zeros = th.zeros(batch_size, k)
    result = make_operator("t4", gamma, 0.8, disagreement=kind).compute(
        rewards=th.randn(batch_size, k),
        terminations=zeros,
        mask=mask,
        next_values=th.randn(batch_size, k),
        q_taken=th.randn(batch_size, k),
        log_pi=log_pi,
        log_mu=log_mu,
        uniform=th.rand(batch_size, k) * 0.999999,
    )
    horizon = ref_horizon(gamma)
    assert result.lengths.tolist() == [min(int(n), horizon) for n in lengths.tolist()]
    assert th.isfinite(result.targets).all()
    valid_later = later_valid(mask)
    assert th.all(result.disagreement_probs[valid_later] == 1.0)


@pytest.mark.parametrize(
    ("kind", "log_pi", "log_mu"),
    [
        ("coupling", 0.3, 0.3),  # pi = mu
        ("coupling", INF, INF),
        ("coupling", -INF, -INF),
        ("coupling", 2.0, 0.5),  # pi > mu
        ("paper", 0.0, 0.0),  # mu = pi = 1
        ("paper", 1.5, 0.2),  # densities above 1: clipped at 0
        ("paper", INF, INF),
    ],
)
def test_t4_p_zero_gives_one(kind, log_pi, log_mu):
    k, batch_size = 6, 4
    mask = (th.arange(k)[None] < th.tensor([1, 3, 6, 6])[:, None]).float()
    full = th.zeros(batch_size, k)
    result = make_operator("t4", 1.0, 1.0, disagreement=kind).compute(
        rewards=th.ones(batch_size, k),
        terminations=full,
        mask=mask,
        next_values=th.ones(batch_size, k),
        q_taken=th.ones(batch_size, k),
        log_pi=th.full((batch_size, k), log_pi),
        log_mu=th.full((batch_size, k), log_mu),
        uniform=th.zeros(batch_size, k),  # even u = 0 does not satisfy u < p = 0
    )
    assert result.lengths.tolist() == [1] * batch_size
    assert th.all(result.disagreement_probs == 0.0)
    assert th.all(result.coefs == 0.0)
    th.testing.assert_close(result.targets, th.full((batch_size,), 2.0))  # 1 + 1 * V_0


# --------------------------------------------------------------------------------------
# 4. lambda_ = 0
# --------------------------------------------------------------------------------------


@pytest.mark.parametrize(("name", "kind"), OPERATOR_VARIANTS, ids=VARIANT_IDS)
@pytest.mark.parametrize("gamma", [0.9, 1.0])
def test_lambda_zero(name, kind, gamma):
    batch = random_segments(24, 8, seed=31)
    inputs = blind(batch, name)
    result = run_operator(make_operator(name, gamma, 0.0, disagreement=kind), inputs)
    r, term, v = batch["rewards"][:, 0].tolist(), batch["terminations"][:, 0].tolist(), batch["next_values"][:, 0].tolist()
    one_step = [r[b] + gamma * (1.0 - term[b]) * v[b] for b in range(24)]
    if name == "nstep":  # nstep ignores lambda_: still the n-step target
        rows = {k: x.tolist() for k, x in inputs.items()}
        lengths = batch["_valid"].sum(1).tolist()
        expected = [
            closed_nstep(gamma, rows["rewards"][b], rows["terminations"][b], rows["next_values"][b], lengths[b])
            for b in range(24)
        ]
        th.testing.assert_close(result.targets, th.tensor(expected), rtol=1e-5, atol=1e-4)
        assert result.lengths.tolist() == lengths
        assert not th.allclose(result.targets, th.tensor(one_step))
    else:
        th.testing.assert_close(result.targets, th.tensor(one_step), rtol=1e-6, atol=1e-6)
        assert result.lengths.tolist() == [1] * 24
        assert th.all(result.coefs == 0.0)


# --------------------------------------------------------------------------------------
# 5. Infinities
# --------------------------------------------------------------------------------------

# (log_pi[1], log_mu[1], retrace ratio, paper proxy, coupling proxy), worked by hand from section 2/4.
INFINITY_CASES = [
    (math.log(0.3), INF, 0.0, 0.7, 1.0),  # deterministic behaviour
    (0.5, INF, 0.0, 0.0, 1.0),  # deterministic behaviour, pi density > 1
    (INF, INF, 1.0, 0.0, 0.0),  # same infinity
    (-INF, -INF, 1.0, 1.0, 0.0),  # same infinity
    (INF, math.log(0.25), 1.0, 0.75, 0.0),
    (-INF, math.log(0.25), 0.0, 1.0, 1.0),
    (math.log(0.25), -INF, 1.0, 1.0, 0.0),
    (200.0, -200.0, 1.0, 1.0, 0.0),  # a ratio that overflows outside log space
    (-200.0, 200.0, 0.0, 1.0, 1.0),
    (150.0, 150.0, 1.0, 0.0, 0.0),
]


def infinity_batch(k=4):
    rows = len(INFINITY_CASES)
    th.manual_seed(41)
    log_pi = th.full((rows, k), -0.5)
    log_mu = th.full((rows, k), -0.5)
    for b, (lp, lm, *_rest) in enumerate(INFINITY_CASES):
        log_pi[b, 1], log_mu[b, 1] = lp, lm
    log_pi[:, 0] = NAN
    log_mu[:, 0] = NAN
    q = th.randn(rows, k)
    q[:, 0] = NAN
    return {
        "rewards": th.randn(rows, k),
        "terminations": th.zeros(rows, k),
        "mask": th.ones(rows, k),
        "next_values": th.randn(rows, k),
        "q_taken": q,
        "log_pi": log_pi,
        "log_mu": log_mu,
    }


@pytest.mark.parametrize("lam", [0.5, 1.0])
def test_infinities_retrace(lam):
    batch = infinity_batch()
    result = make_operator("retrace", 0.9, lam).compute(**batch)
    expected = th.tensor([lam * case[2] for case in INFINITY_CASES])
    th.testing.assert_close(result.coefs[:, 1], expected, rtol=1e-6, atol=1e-7)
    assert result.lengths.tolist() == [4 if case[2] > 0 else 1 for case in INFINITY_CASES]
    for tensor in result.targets, result.coefs:
        assert th.isfinite(tensor).all()
    # (Lengths are checked against the hand values above: exp(-400) is 0 in float32, not in Python floats.)
    ref_targets, _, _, _ = ref_batch("retrace", 0.9, lam, batch)
    th.testing.assert_close(result.targets, th.tensor(ref_targets), rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize(("kind", "column"), [("paper", 3), ("coupling", 4)])
def test_infinities_t4(kind, column):
    batch = infinity_batch()
    rows = len(INFINITY_CASES)
    batch["uniform"] = th.full((rows, 4), 0.5)
    result = make_operator("t4", 0.9, 1.0, disagreement=kind).compute(**batch)
    expected = th.tensor([case[column] for case in INFINITY_CASES])
    th.testing.assert_close(result.disagreement_probs[:, 1], expected, rtol=1e-6, atol=1e-6)
    for tensor in result.targets, result.coefs, result.disagreement_probs:
        assert th.isfinite(tensor).all()
    ref_targets, ref_lengths, _, _ = ref_batch("t4", 0.9, 1.0, batch, kind)
    th.testing.assert_close(result.targets, th.tensor(ref_targets), rtol=1e-5, atol=1e-5)
    assert result.lengths.tolist() == ref_lengths


# --------------------------------------------------------------------------------------
# 6. Programming interface
# --------------------------------------------------------------------------------------


def test_unknown_name_lists_valid_names():
    with pytest.raises(ValueError) as excinfo:
        make_operator("tree_backup", gamma=0.9)
    message = str(excinfo.value)
    assert "tree_backup" in message
    for name in BUILTIN:
        assert name in message


@pytest.mark.parametrize("name", BUILTIN)
@pytest.mark.parametrize(("gamma", "lam"), [(0.9, -0.1), (0.9, 1.1), (-0.1, 0.5), (1.01, 0.5), (0.9, NAN)])
def test_out_of_range_gamma_lambda(name, gamma, lam):
    with pytest.raises(ValueError):
        make_operator(name, gamma=gamma, lambda_=lam)


@pytest.mark.parametrize("name", BUILTIN)
@pytest.mark.parametrize(("gamma", "lam"), [(0.0, 0.0), (1.0, 1.0)])
def test_bounds_are_accepted(name, gamma, lam):
    op = make_operator(name, gamma=gamma, lambda_=lam)
    assert op.gamma == gamma and op.lambda_ == lam


def test_disagreement_options():
    assert make_operator("t4", 0.9).disagreement == "paper"  # the default
    assert make_operator("t4", 0.9, disagreement="coupling").disagreement == "coupling"
    with pytest.raises(ValueError):
        make_operator("t4", 0.9, disagreement="tv")
    with pytest.raises(ValueError):
        T4(0.9, 1.0, disagreement="Paper")


@pytest.mark.parametrize("name", ["one_step", "nstep", "pql", "retrace"])
def test_disagreement_only_for_t4(name):
    with pytest.raises(ValueError):
        make_operator(name, 0.9, 1.0, disagreement="paper")
    assert type(make_operator(name, 0.9, 1.0, disagreement=None)) is OPERATORS[name]


def test_instance_gamma_must_match():
    op = T4(0.9, 0.7, disagreement="coupling")
    assert make_operator(op, gamma=0.9) is op
    with pytest.raises(ValueError):
        make_operator(op, gamma=0.99)
    with pytest.raises(ValueError):
        make_operator(Retrace(0.99), gamma=0.9)


def test_reads_table():
    expected = {
        "one_step": {"rewards", "terminations", "next_values"},
        "nstep": {"rewards", "terminations", "mask", "next_values"},
        "pql": {"rewards", "terminations", "mask", "next_values"},
        "retrace": ALL_INPUTS,
        "t4": ALL_INPUTS,
    }
    for name, reads in expected.items():
        assert set(OPERATORS[name].reads) == reads, name
        op = make_operator(name, 0.9)
        assert set(op.reads) == reads
        assert op.reads_behaviour == (name in ("retrace", "t4"))
        assert op.reads_target_policy == (name in ("retrace", "t4"))
        assert op.name == name


class _HalfTrace(TraceOperator):
    """User-defined Retrace-family operator: c_j = lambda / 2."""

    reads = frozenset({"rewards", "terminations", "mask", "next_values", "q_taken"})

    def traces(self, mask, log_pi=None, log_mu=None, uniform=None, generator=None):
        coefs = th.full(mask.shape, 0.5 * self.lambda_, dtype=th.float32)
        return Traces(th.where(later_valid(mask), coefs, th.zeros_like(coefs)))


class _QuarterTrace(_HalfTrace):
    def traces(self, mask, log_pi=None, log_mu=None, uniform=None, generator=None):
        coefs = th.full(mask.shape, 0.25 * self.lambda_, dtype=th.float32)
        return Traces(th.where(later_valid(mask), coefs, th.zeros_like(coefs)))


@pytest.fixture
def registry():
    saved = dict(OPERATORS)
    yield OPERATORS
    OPERATORS.clear()
    OPERATORS.update(saved)


def test_register_operator(registry):
    cls = register_operator("test_half_trace")(_HalfTrace)
    assert cls is _HalfTrace
    assert registry["test_half_trace"] is _HalfTrace
    op = make_operator("test_half_trace", gamma=0.9, lambda_=0.8)
    assert isinstance(op, _HalfTrace) and op.name == "test_half_trace"
    with pytest.raises(ValueError) as excinfo:
        make_operator("nope", gamma=0.9)
    assert "test_half_trace" in str(excinfo.value)
    # Its targets follow the Retrace recursion with c_j = 0.4.
    batch = random_segments(12, 6, seed=51)
    inputs = blind(batch, "pql")
    inputs["q_taken"] = batch["q_taken"]
    result = run_operator(op, inputs)
    rows = {k: v.tolist() for k, v in inputs.items()}
    expected = []
    for b in range(12):
        length = ref_valid_length(rows["mask"][b])
        c = [0.4 if 1 <= j < length else 0.0 for j in range(6)]
        expected.append(
            ref_recursion(
                "custom",
                0.9,
                0.8,
                rows["rewards"][b],
                rows["terminations"][b],
                length,
                rows["next_values"][b],
                rows["q_taken"][b],
                c,
            )
        )
    th.testing.assert_close(result.targets, th.tensor(expected), rtol=1e-5, atol=1e-4)
    assert result.lengths.tolist() == batch["_valid"].sum(1).tolist()
    # Registering the same class again under its name is harmless; another class is not.
    register_operator("test_half_trace")(_HalfTrace)
    with pytest.raises(ValueError):
        register_operator("test_half_trace")(_QuarterTrace)
    assert registry["test_half_trace"] is _HalfTrace
    with pytest.raises(ValueError):
        register_operator("t4")(_QuarterTrace)
    assert registry["t4"] is T4
    register_operator("test_half_trace", overwrite=True)(_QuarterTrace)
    assert registry["test_half_trace"] is _QuarterTrace
    assert isinstance(make_operator("test_half_trace", 0.9), _QuarterTrace)


def test_register_operator_rejects_non_operators(registry):
    class NotAnOperator:
        pass

    with pytest.raises(TypeError):
        register_operator("test_not_an_operator")(NotAnOperator)
    with pytest.raises(TypeError):
        register_operator("test_not_an_operator")(lambda gamma: None)
    assert "test_not_an_operator" not in registry


def test_registry_cleanup_happened():
    assert not any(name.startswith("test_") for name in OPERATORS)
    assert set(BUILTIN) <= set(OPERATORS)
    assert OPERATORS["t4"] is T4


def _half_inputs(batch_size, k):
    th.manual_seed(61)
    log_mu = th.zeros(batch_size, k)
    return {
        "rewards": th.randn(batch_size, k),
        "terminations": th.zeros(batch_size, k),
        "mask": th.ones(batch_size, k),
        "next_values": th.randn(batch_size, k),
        "q_taken": th.randn(batch_size, k),
        "log_pi": log_mu + math.log(0.5),  # coupling proxy p = 0.5
        "log_mu": log_mu,
    }


def test_t4_generator_draws():
    batch_size, k = 2000, 6
    inputs = _half_inputs(batch_size, k)
    op = make_operator("t4", 0.99, 1.0, disagreement="coupling")
    first = op.compute(**inputs, generator=th.Generator().manual_seed(3))
    again = op.compute(**inputs, generator=th.Generator().manual_seed(3))
    other = op.compute(**inputs, generator=th.Generator().manual_seed(4))
    assert th.equal(first.targets, again.targets)
    assert th.equal(first.lengths, again.lengths)
    assert th.equal(first.coefs, again.coefs)
    assert not th.equal(first.lengths, other.lengths)
    # A_j ~ Bernoulli(0.5): P(K_hat >= 2) = 0.5, P(K_hat >= 3) = 0.25, P(K_hat = 6) = 1/32.
    lengths = first.lengths.double()
    assert abs((lengths >= 2).double().mean().item() - 0.5) < 0.05
    assert abs((lengths >= 3).double().mean().item() - 0.25) < 0.04
    assert abs((lengths == 6).double().mean().item() - 1 / 32) < 0.015
    # Without a generator, the global RNG.
    th.manual_seed(5)
    a = op.compute(**inputs)
    th.manual_seed(5)
    b = op.compute(**inputs)
    assert th.equal(a.targets, b.targets) and th.equal(a.lengths, b.lengths)


@pytest.mark.parametrize("shape", [(4, 7), (4,), (3, 6), (4, 6, 1)])
def test_t4_uniform_wrong_shape(shape):
    inputs = _half_inputs(4, 6)
    with pytest.raises(ValueError):
        make_operator("t4", 0.9).compute(**inputs, uniform=th.rand(shape))


def test_the_path_training_takes_cannot_be_overridden():
    for method in ("compute", "complete", "targets"):
        with pytest.raises(TypeError, match=f"overrides {method}: .* traces\\(\\) then returns\\(\\)"):
            type("Sneaky", (TraceOperator,), {method: lambda self, *a, **k: None, "traces": _HalfTrace.traces})


def test_closed_form_and_option_choices_are_checked_at_definition():
    with pytest.raises(TypeError, match="closed_form needs bootstrap_all = False and no q_taken"):
        type("Wrong", (NStep,), {"reads": frozenset({"rewards", "terminations", "mask", "next_values", "q_taken"})})
    with pytest.raises(TypeError, match=r"option_choices names \['scale'\], which its constructor does not take"):
        type("Wrong", (_HalfTrace,), {"option_choices": {"scale": (1, 2)}})
    # overriding returns() alone gives up the closed form; overriding both keeps it
    assert not type("Halved", (NStep,), {"returns": NStep.returns}).closed_form
    assert type("Both", (NStep,), {"returns": NStep.returns, "returns_from_last": NStep.returns_from_last}).closed_form


def test_closed_form_complete_equals_the_recursion_with_quantiles():
    """``complete`` of a closed-form operator from ``last_values`` [B, N] equals the general recursion per quantile."""
    gen = th.Generator().manual_seed(0)
    batch, k, n = 64, 5, 3
    mask = (th.arange(k)[None, :] < th.randint(1, k + 1, (batch, 1), generator=gen)).float()
    rewards, values = th.randn(batch, k, generator=gen), th.randn(batch, k, n, generator=gen)
    terminations = th.zeros(batch, k)
    terminations[:8, 0] = 1.0
    op = make_operator("nstep", 0.9)
    traces = op.traces(mask > 0)
    lengths = effective_lengths(traces.coefs)
    last = values[th.arange(batch), lengths - 1]  # [B, N]
    fast = op.complete(traces, rewards, terminations, mask, lengths=lengths, last_values=last)
    picked = op.complete(traces, rewards, terminations, mask, values)
    for q in range(n):
        general = nstep_return(rewards, terminations, mask, values[:, :, q], 0.9)
        th.testing.assert_close(fast.targets[:, q], general, rtol=1e-6, atol=1e-6)
    th.testing.assert_close(picked.targets, fast.targets)
    with pytest.raises(ValueError, match="is not closed_form"):
        make_operator("pql", 0.9).complete(traces, rewards, terminations, mask, last_values=last)


def test_registry_calls_its_subscribers_once_per_registration(registry):
    seen = []
    OPERATORS.subscribe(seen.append)
    OPERATORS.subscribe(seen.append)  # once per callback
    try:
        register_operator("test_half_trace")(_HalfTrace)
        assert seen == ["test_half_trace"]
    finally:
        OPERATORS.unsubscribe(seen.append)


def test_the_renamed_keywords_still_work_with_a_deprecation_warning():
    """The old keyword of a renamed argument gives the new one's result, warns, and cannot be given with it."""
    generator = th.Generator().manual_seed(0)
    coefs = (th.rand(4, 5, generator=generator) > 0.3).float()
    coefs[:, 0] = 0.0
    with pytest.warns(DeprecationWarning, match="use coefs="):
        old = effective_lengths(traces=coefs)
    assert th.equal(old, effective_lengths(coefs))
    log_pi, log_mu = th.log(th.rand(4, 5, generator=generator)), th.log(th.rand(4, 5, generator=generator))
    mask = th.ones(4, 5)
    with pytest.warns(DeprecationWarning, match="use disagreement="):
        old = disagreement_probability(log_pi, log_mu, mask, kind="coupling")
    assert th.equal(old, disagreement_probability(log_pi, log_mu, mask, disagreement="coupling"))
    assert not th.equal(old, disagreement_probability(log_pi, log_mu, mask))  # the paper's proxy differs
    with pytest.raises(TypeError, match="both traces= and coefs="):
        effective_lengths(traces=coefs, coefs=coefs)
    lengths = valid_lengths(mask)
    rewards, terminations, values = th.rand(4, 5, generator=generator), th.zeros(4, 5), th.rand(4, generator=generator)
    with pytest.warns(DeprecationWarning, match="use valid_lengths="):
        old = nstep_return_from_last(rewards, terminations, lengths=lengths, last_values=values, gamma=0.9)
    assert th.equal(old, nstep_return_from_last(rewards, terminations, lengths, values, 0.9))


def test_the_tensor_p_under_its_old_name_disagreement_still_reads_with_a_deprecation_warning():
    """
    ``Traces.disagreement`` and ``TraceResult.disagreement`` (the tensor ``p`` until 0.3.0) are ``disagreement_probs``,
    with a warning that names it; ``Traces(coefs, disagreement=p)`` builds the same traces, and cannot be given both.
    T4's option keeps its name.
    """
    generator = th.Generator().manual_seed(1)
    mask = th.ones(3, 4)
    log_pi, log_mu = th.log(th.rand(3, 4, generator=generator)), th.log(th.rand(3, 4, generator=generator))
    op = make_operator("t4", 0.9, 0.5, disagreement="coupling")
    traces = op.traces(mask, log_pi, log_mu, generator=generator)
    assert op.disagreement == "coupling" and traces._fields == ("coefs", "disagreement_probs")
    assert traces.disagreement_probs is not None and (traces.disagreement_probs[:, 1:] > 0).any()
    with pytest.warns(DeprecationWarning, match="Traces.disagreement .* use Traces.disagreement_probs"):
        assert traces.disagreement is traces.disagreement_probs
    result = op.compute(th.rand(3, 4, generator=generator), th.zeros(3, 4), mask, th.rand(3, 4), th.rand(3, 4), log_pi, log_mu)
    with pytest.warns(DeprecationWarning, match="TraceResult.disagreement .* use TraceResult.disagreement_probs"):
        assert result.disagreement is result.disagreement_probs
    with pytest.warns(DeprecationWarning, match=r"use Traces\(disagreement_probs=...\)"):
        old = Traces(traces.coefs, disagreement=traces.disagreement_probs)
    assert old == (traces.coefs, traces.disagreement_probs) and isinstance(old, Traces)
    with pytest.raises(TypeError, match="both disagreement= and disagreement_probs="):
        Traces(traces.coefs, traces.disagreement_probs, disagreement=traces.disagreement_probs)
