"""
DeepMind Control tasks (``sb3_t4.envs``): the Gymnasium ids, flat observations, seeding and episode ends, SACMultiStep on
them directly, ``sac_t4`` through RL Zoo in a subprocess (the route the benchmark runner takes), the packaged YAML
entries, the ``sparse`` preset and the reference scores.

Needs dm-control and shimmy (the ``dmc`` extra, also in ``tests``).
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import dm_control.suite
import gymnasium as gym
import numpy as np
import pytest
import yaml
from conftest import zoo_env

from sb3_t4 import SACMultiStep, envs
from sb3_t4.experiments import presets, references
from sb3_t4.experiments.runner import TRACE_KEYS, baseline_config
from sb3_t4.zoo import hyperparams_path

SWINGUP = "dmc-cartpole-swingup_sparse-v0"
CATCH = "dmc-ball_in_cup-catch-v0"
SAC_ALGOS = ("sac_t4", "sac_pql", "sac_retrace", "sac_nstep")


def test_ids_name_the_suites_tasks():
    assert envs.dmc_id("cartpole", "swingup_sparse") == SWINGUP
    assert envs.parse_dmc_id(CATCH) == ("ball_in_cup", "catch")
    assert set(envs.DMC_TASKS) <= set(dm_control.suite.ALL_TASKS)
    assert {("cartpole", "swingup_sparse"), ("ball_in_cup", "catch")} <= set(envs.DMC_TASKS)
    assert envs.register_envs() == envs.register_envs()  # idempotent
    assert all(envs.dmc_id(*task) in gym.registry for task in envs.DMC_TASKS)
    with pytest.raises(ValueError, match="not a DeepMind Control id"):
        envs.parse_dmc_id("Hopper-v5")
    with pytest.raises(ValueError, match="no task cartpole-juggle"):
        envs.make_dmc("cartpole", "juggle")


def test_flat_observations_seeding_and_episode_end():
    env = gym.make(SWINGUP)
    assert isinstance(env.observation_space, gym.spaces.Box) and env.observation_space.shape == (5,)
    assert env.action_space.shape == (1,) and np.all(env.action_space.low == -1) and np.all(env.action_space.high == 1)
    first, _ = env.reset(seed=3)
    again, _ = gym.make(SWINGUP).reset(seed=3)
    other, _ = env.reset(seed=4)
    np.testing.assert_array_equal(first, again)
    assert not np.array_equal(first, other)
    assert env.observation_space.contains(first.astype(env.observation_space.dtype))
    env.action_space.seed(0)
    total, steps = 0.0, 0
    while True:
        observation, reward, terminated, truncated, _ = env.step(env.action_space.sample())
        assert 0.0 <= reward <= 1.0 and observation.shape == (5,)
        total, steps = total + reward, steps + 1
        if terminated or truncated:
            break
    assert (steps, terminated, truncated) == (1000, False, True)  # the suite's time limit, a truncation
    assert 0.0 <= total <= 1000.0
    # the Dict observation is still available
    raw = envs.make_dmc("ball_in_cup", "catch", flatten=False)
    assert isinstance(raw.observation_space, gym.spaces.Dict)
    flat = gym.make(CATCH)
    np.testing.assert_array_equal(flat.reset(seed=0)[0], gym.spaces.flatten(raw.observation_space, raw.reset(seed=0)[0]))


def test_sac_multistep_trains_on_a_dmc_id_directly():
    model = SACMultiStep(
        "MlpPolicy", SWINGUP, operator="t4", learning_starts=50, batch_size=16, policy_kwargs=dict(net_arch=[16]), seed=0
    )
    model.learn(120)
    assert model.num_timesteps == 120 and model.replay_buffer.pos == 120
    assert np.isfinite(model.logger.name_to_value["train/trace_length"])


def test_sac_t4_through_the_zoo(tmp_path: Path):
    """The runner's route: ``python -m rl_zoo3.train`` without --gym-packages (the import hook registers the ids)."""
    env = zoo_env()
    command = [sys.executable, "-m", "rl_zoo3.train", "--algo", "sac_t4", "--env", SWINGUP, "-n", "300", "--seed", "0"]
    command += ["-f", "logs", "--eval-freq", "200", "--eval-episodes", "1", "--n-eval-envs", "1", "--num-threads", "1"]
    command += [
        "-params",
        "learning_starts:100",
        "policy_kwargs:dict(net_arch=[32])",
        "operator_kwargs:dict(disagreement='coupling')",
    ]
    result = subprocess.run(command, cwd=tmp_path, env=env, capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-3000:]
    run = tmp_path / "logs" / "sac_t4" / f"{SWINGUP}_1"
    with open(run / SWINGUP / "config.yml") as file:
        config = dict(yaml.unsafe_load(file))
    assert (config["operator"], config["operator_kwargs"], config["learning_starts"]) == (
        "t4",
        {"disagreement": "coupling"},
        100,
    )
    evaluations = np.load(run / "evaluations.npz")
    assert list(evaluations["timesteps"]) == [200] and evaluations["ep_lengths"][0, 0] == 1000
    assert (run / f"{SWINGUP}.zip").is_file()


@pytest.mark.parametrize("env_id", [SWINGUP, CATCH])
def test_packaged_yaml_differs_only_in_the_trace_keys(env_id):
    entries = {}
    for algo in SAC_ALGOS:
        with open(hyperparams_path(algo)) as file:
            entries[algo] = yaml.safe_load(file)[env_id]
    common = {key: value for key, value in entries["sac_t4"].items() if key not in TRACE_KEYS}
    for algo, entry in entries.items():
        assert {key: value for key, value in entry.items() if key not in TRACE_KEYS} == common, algo
        assert entry["operator"] == algo.split("_")[1] and entry["cap_length"] == 5 and entry["lambda_"] == 0.7
    assert common["learning_starts"] == 5000 and common["batch_size"] == 100 and common["learning_rate"] == 1e-3
    assert baseline_config("sac", env_id) == {env_id: common}  # the one-step baseline's entry


def test_sparse_preset():
    preset = presets.get_preset("sparse")
    assert [v.name for v in preset.variants] == ["sac", "sac_n5", "sac_pql", "sac_t4", "sac_t4_coupling"]
    assert [budget.env for budget in preset.envs] == [SWINGUP] and preset.seeds == (0, 1, 2)
    assert set(preset.t4) | set(preset.baselines) == {v.name for v in preset.variants}
    assert dict(preset.variant("sac_n5").params) == {"n_steps": "5"}
    assert dict(preset.variant("sac_t4_coupling").params) == {"operator_kwargs": "dict(disagreement='coupling')"}
    assert 1.5 < presets.estimate_cost(preset)["core_hours"] < 2.5  # about an hour with 2 workers


def test_sparse_catch_preset_runs_the_sparse_variants_on_catch():
    preset, sparse = presets.get_preset("sparse-catch"), presets.get_preset("sparse")
    assert preset.variants == sparse.variants and (preset.t4, preset.baselines) == (sparse.t4, sparse.baselines)
    (budget,) = preset.envs
    assert (budget.env, budget.steps, budget.eval_freq, budget.eval_episodes) == (CATCH, 20_000, 1_000, 5)
    assert preset.seeds == (0, 1, 2, 3, 4) and dict(budget.params) == dict(sparse.envs[0].params)
    assert 1.2 < presets.estimate_cost(preset)["core_hours"] < 2.2  # about an hour with 2 workers


def test_dmc_references():
    reference = references.reference_for(SWINGUP)
    assert reference is not None and reference.random is None and reference.expert == 1000.0
    assert references.reference_for(CATCH).expert == 1000.0
    mean, _ = references.measure_random(SWINGUP, episodes=1)
    assert 0.0 <= mean < 100.0  # a random cart almost never holds the pole up
