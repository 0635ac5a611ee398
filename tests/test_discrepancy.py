"""
The next-state discrepancy command (``python -m sb3_t4.experiments discrepancy``): restoring the MuJoCo state gives the
next state of stepping a copy of the simulator, the distances and their normalisations by hand, and the command end to
end at a tiny budget (a few training steps of SAC-T4 on Hopper-v5, 30 states), then again from the saved models.
"""

from __future__ import annotations

import json
from pathlib import Path

import gymnasium as gym
import mujoco
import numpy as np
import pandas as pd
import pytest

from sb3_t4.experiments import discrepancy
from sb3_t4.experiments.__main__ import main as experiments_main

ENV = "Hopper-v5"


def advanced_env(steps: int = 25, seed: int = 0) -> gym.Env:
    env = gym.make(ENV)
    env.reset(seed=seed)
    env.action_space.seed(seed)
    for _ in range(steps):
        env.step(env.action_space.sample())
    return env


def test_restored_state_steps_like_a_copy_of_the_simulator():
    env = advanced_env()
    state = discrepancy.get_state(env)
    # a copy: another Hopper whose MjData is a full copy of this one's
    copy = gym.make(ENV)
    copy.reset(seed=123)
    mujoco.mj_copyData(copy.unwrapped.data, copy.unwrapped.model, env.unwrapped.data)
    action = np.array([0.3, -0.7, 0.9], dtype=np.float32)
    expected, *_ = copy.unwrapped.step(action)
    # the original moves on (several random steps), then goes back to the saved state
    for _ in range(7):
        env.step(env.action_space.sample())
    np.testing.assert_array_equal(discrepancy.step_from(env, state, action), expected)
    np.testing.assert_array_equal(discrepancy.step_from(env, state, action), expected)  # again: the same
    other = discrepancy.step_from(env, state, -action)
    assert not np.allclose(other, expected)  # the action matters
    # the saved state is the whole integration state: restoring it restores the observation of that state
    discrepancy.set_state(env, state)
    np.testing.assert_array_equal(discrepancy.get_state(env), state)


def test_collect_states_records_the_visited_states():
    env = gym.make(ENV)
    rng = np.random.default_rng(0)
    observations, states = discrepancy.collect_states(env, discrepancy.uniform_policy(env.action_space), 12, rng, stride=3)
    assert observations.shape == (12, 11) and len(states) == 12
    for observation, state in zip(observations, states, strict=True):
        discrepancy.set_state(env, state)
        np.testing.assert_allclose(env.unwrapped._get_obs(), observation)
    with pytest.raises(ValueError, match="positive"):
        discrepancy.collect_states(env, discrepancy.uniform_policy(env.action_space), 0, rng)


def test_distances_and_normalisations_by_hand():
    pi_points = np.array([[0.0, 0.0], [1.0, 0.0], [0.0, 0.0]])
    beta_points = np.array([[3.0, 4.0], [1.0, 0.0], [0.0, 1.0]])  # distances 5, 0, 1
    pooled = np.concatenate([pi_points, beta_points])
    result = discrepancy.normalised_distances(pi_points, beta_points, pooled, np.random.default_rng(0), pairs=20_000)
    np.testing.assert_allclose(result["none"], [5, 0, 1])
    np.testing.assert_allclose(result["max"], [1, 0, 0.2])
    # diameter of the pooled cloud: (0, 0) to (3, 4)
    np.testing.assert_allclose(result["diameter"], [1, 0, 0.2])
    far = discrepancy.normalised_distances(
        pi_points, beta_points, np.concatenate([pooled, [[-3.0, -4.0]]]), np.random.default_rng(0)
    )
    np.testing.assert_allclose(far["diameter"], [0.5, 0, 0.1])  # (-3, -4) to (3, 4)
    first, second = np.random.default_rng(0).integers(len(pooled), size=(2, 20_000))
    typical = np.median(np.linalg.norm(pooled[first] - pooled[second], axis=1))
    np.testing.assert_allclose(result["random_pair"], np.array([5, 0, 1]) / typical)
    same = discrepancy.normalised_distances(pi_points, pi_points, pooled, np.random.default_rng(0))
    assert all(np.all(values == 0) for values in same.values())  # no discrepancy: 0, not nan


def test_embeddings():
    rng = np.random.default_rng(0)
    pi_next = rng.normal(size=(200, 5)) * np.array([10.0, 1.0, 1.0, 0.1, 0.0])  # scales differ, one constant column
    beta_next = {"b": pi_next + rng.normal(size=(200, 5)) * 0.1}
    pi_points, points, info = discrepancy.embed(pi_next, beta_next, "standardised")
    scale = np.concatenate([pi_next, beta_next["b"]]).std(axis=0)
    scale[4] = 1.0
    np.testing.assert_allclose(pi_points, pi_next / scale)
    pi_points, points, info = discrepancy.embed(pi_next, beta_next, "pca3_pooled")
    assert pi_points.shape == (200, 3) and points["b"].shape == (200, 3)
    explained = info["explained_variance"]
    assert np.all(np.diff(explained) <= 1e-12) and 0 < explained.sum() <= 1 + 1e-12
    # a projection on orthonormal axes never lengthens a difference
    standardised = discrepancy.embed(pi_next, beta_next, "standardised")
    full = np.linalg.norm(standardised[0] - standardised[1]["b"], axis=1)
    assert np.all(np.linalg.norm(pi_points - points["b"], axis=1) <= full + 1e-9)
    with pytest.raises(ValueError, match="unknown embedding"):
        discrepancy.embed(pi_next, beta_next, "tsne")


def test_measure_on_random_policies():
    env = gym.make(ENV)
    uniform = discrepancy.uniform_policy(env.action_space)
    zero = lambda observation, rng: np.zeros(3, dtype=np.float32)  # noqa: E731
    result = discrepancy.measure(env, zero, {"uniform": uniform, "zero": zero}, n_states=40, stride=2, seed=1)
    rows = {(r["embedding"], r["behaviour"], r["normalisation"]): r for r in result.summary()}
    assert len(rows) == len(discrepancy.EMBEDDINGS) * 2 * len(discrepancy.NORMALISATIONS)
    for embedding in discrepancy.EMBEDDINGS:
        assert rows[(embedding, "zero", "none")]["max"] == 0.0  # the same action from the same state: the same next state
        uniform_rows = {n: rows[(embedding, "uniform", n)] for n in discrepancy.NORMALISATIONS}
        assert uniform_rows["none"]["median"] > 0
        assert uniform_rows["max"]["max"] == pytest.approx(1.0)
        assert 0 < uniform_rows["diameter"]["p90"] <= 1.0
        assert uniform_rows["max"]["median"] <= uniform_rows["max"]["p90"] <= 1.0
    assert np.all(result.per_dimension["zero"] == 0) and result.per_dimension["uniform"].shape == (11,)
    assert result.per_dimension["uniform"].max() > 0
    with pytest.raises(ValueError, match="names the target policy"):
        discrepancy.measure(env, zero, {"pi": zero}, n_states=2)


def test_command_end_to_end(tmp_path: Path):
    out = tmp_path / "trained"
    common = ["--states", "30", "--stride", "2", "--seed", "0"]
    train = ["--train-steps", "130", "--learning-starts", "100", "--checkpoints", "110"]
    code = experiments_main(["discrepancy", *train, "--behaviours", "uniform", "pi", "--out", str(out), *common])
    assert code == 0
    summary = pd.read_csv(out / "summary.csv")
    assert set(summary.behaviour) == {"uniform", "pi_resample", "checkpoint_110"}
    assert set(summary.normalisation) == set(discrepancy.NORMALISATIONS)
    distances = pd.read_csv(out / "distances.csv")
    assert len(distances) == 30 * 3 * len(discrepancy.EMBEDDINGS)
    for name in ("histogram.png", "embedding.png", "summary.md"):
        assert (out / name).stat().st_size > 0
    text = (out / "summary.md").read_text()
    assert "python -m sb3_t4.experiments discrepancy --train-steps 130" in text and "trained by this command" in text
    assert json.loads((out / "meta.json").read_text())["command"].startswith("python -m sb3_t4.experiments discrepancy")

    # pi from a run folder (its <env>.zip), the checkpoint as a behaviour
    run = tmp_path / "run"
    run.mkdir()
    (run / f"{ENV}.zip").write_bytes((out / "models" / "sac_t4_130_steps.zip").read_bytes())
    again = tmp_path / "loaded"
    checkpoint = out / "models" / "sac_t4_110_steps.zip"
    args = ["discrepancy", "--model", str(run), "--behaviours", str(checkpoint), "--deterministic", "--out", str(again)]
    assert experiments_main(args + common) == 0
    assert set(pd.read_csv(again / "summary.csv").behaviour) == {"checkpoint_110"}
    assert "130 training steps" in (again / "summary.md").read_text()
    with pytest.raises(FileNotFoundError, match="no model at"):
        experiments_main(["discrepancy", "--model", str(tmp_path / "missing.zip"), "--out", str(again)])
    with pytest.raises(FileNotFoundError, match="no final model"):
        experiments_main(["discrepancy", "--model", str(tmp_path), "--out", str(again)])
