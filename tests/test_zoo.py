"""
RL Zoo and Optuna: the literal zoo commands in subprocesses (tiny budgets), the import hook, packaged YAML, samplers.

The subprocess tests need the package installed with its hook (``pip install -e ".[tests]"``); every
one runs in a temporary folder with ``OMP_NUM_THREADS=1`` and overrides ``learning_starts`` (the
YAML's 10000 would mean no update at these budgets) and, where the sampler does not choose it, the
network size. Continuous algorithms (SAC/TD3/TQC backbones) run on Pendulum-v1, discrete ones (DQN/QR-DQN)
on CartPole-v1.
"""

from __future__ import annotations

import argparse
import importlib
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import optuna
import pytest
import rl_zoo3  # noqa: F401
import yaml
from conftest import zoo_env

import sb3_t4
import sb3_t4_zoo_hook
from sb3_t4.zoo import ZOO_ALGOS, DQNPengQLambda, QRDQNNStep, SACNStep, TD3Retrace, hyperparams_dir, hyperparams_path, register

REPO = Path(__file__).resolve().parent.parent
TIMEOUT = 240
LEARNING_STARTS = "learning_starts:100"
TINY_NET = "policy_kwargs:dict(net_arch=[32])"
MUJOCO = ("Hopper-v5", "HalfCheetah-v5", "Walker2d-v5", "Ant-v5", "Humanoid-v5")
OTHER_ENVS = ("InvertedPendulum-v5", "Pendulum-v1", "LunarLanderContinuous-v3", "default")
CONTINUOUS = sorted(algo for algo, zoo_algo in ZOO_ALGOS.items() if zoo_algo.backbone in ("sac", "td3"))
DISCRETE = sorted(algo for algo, zoo_algo in ZOO_ALGOS.items() if zoo_algo.backbone in ("dqn", "qrdqn"))
TQC_ALGOS = sorted(algo for algo, zoo_algo in ZOO_ALGOS.items() if zoo_algo.backbone == "tqc")
CROSSQ_ALGOS = sorted(algo for algo, zoo_algo in ZOO_ALGOS.items() if zoo_algo.backbone == "crossq")
ATARI = ("PongNoFrameskip-v4", "BreakoutNoFrameskip-v4")
CLASSIC_CONTROL = ("CartPole-v1", "LunarLander-v3", "MountainCar-v0", "Acrobot-v1")
TRACE_KEYS = ("operator", "cap_length", "lambda_", "operator_kwargs", "chunk_length")


def python(*args: str, cwd: Path, check: bool = True, **extra_env: str) -> subprocess.CompletedProcess:
    """``python ARGS`` in ``cwd``; on an unexpected exit status, fail with the end of its output."""
    result = subprocess.run(
        [sys.executable, *args], cwd=cwd, env=zoo_env(**extra_env), capture_output=True, text=True, timeout=TIMEOUT
    )
    if check and result.returncode != 0:
        pytest.fail(
            f"python {' '.join(args)} exited with {result.returncode}:\n{result.stdout[-3000:]}\n{result.stderr[-3000:]}"
        )
    return result


def python_concurrently(*commands: list[str], cwd: Path) -> list[str]:
    """``python COMMAND`` for each command, all at once; fail unless every one exits with 0; their outputs."""
    workers = [
        subprocess.Popen(
            [sys.executable, *command], cwd=cwd, env=zoo_env(), stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True
        )
        for command in commands
    ]
    outputs = [worker.communicate(timeout=TIMEOUT)[0] for worker in workers]
    for command, worker, output in zip(commands, workers, outputs, strict=True):
        if worker.returncode != 0:
            pytest.fail(f"python {' '.join(command)} exited with {worker.returncode}:\n{output[-3000:]}")
    return outputs


def run_dir(log_folder: Path, algo: str, env_id: str, run: int = 1) -> Path:
    return log_folder / algo / f"{env_id}_{run}"


def saved_config(run: Path, env_id: str) -> dict:
    with open(run / env_id / "config.yml") as file:
        return dict(yaml.load(file, Loader=yaml.UnsafeLoader))


def trace_params(algo: str) -> dict[str, object]:
    """Non-default trace parameters for ``-params`` (checked on the saved model)."""
    operator = ZOO_ALGOS[algo].operator
    params: dict[str, object] = {"cap_length": 3}
    if operator != "nstep":
        params["lambda_"] = 0.5
    if operator == "t4":
        params["operator_kwargs"] = {"disagreement": "coupling"}
    return params


def as_cli(params: dict[str, object]) -> list[str]:
    return [f"{key}:{value!r}" for key, value in params.items()]


def check_model(path: Path, algo: str, operator: str, params: dict[str, object]):
    model = ZOO_ALGOS[algo].cls.load(path, device="cpu")
    assert model.trace_operator.name == operator
    for key, value in params.items():
        assert getattr(model, key) == value, key
    return model


def env_of(algo: str) -> str:
    """The small task of the subprocess tests: Pendulum-v1 for SAC/TD3, CartPole-v1 for DQN/QR-DQN."""
    return "CartPole-v1" if algo in DISCRETE else "Pendulum-v1"


# ---------------------------------------------------------------------------------- the import hook


def test_plain_python_imports_only_the_tiny_hook(tmp_path):
    """``python -c "import json"``: no rl_zoo3 (nor sb3_t4, torch, optuna); the hook adds one module and nothing else."""
    code = "import json, sys; print(json.dumps(sorted(sys.modules)))"
    modules = set(json.loads(python("-c", code, cwd=tmp_path).stdout))
    heavy = {name for name in modules if name.split(".")[0] in ("rl_zoo3", "sb3_t4", "torch", "optuna", "stable_baselines3")}
    assert not heavy
    assert "sb3_t4_zoo_hook" in modules, "the .pth of the import hook is not installed in this environment"
    modules_off = set(json.loads(python("-c", code, cwd=tmp_path, SB3_T4_NO_ZOO_HOOK="1").stdout))
    assert modules == modules_off  # switched on or off, start-up imports the same (tiny) module


def test_hook_registers_right_after_rl_zoo3_and_can_be_switched_off(tmp_path):
    code = (
        "import json, sys, rl_zoo3\n"
        "from rl_zoo3.utils import ALGOS\n"
        "from rl_zoo3.hyperparams_opt import HYPERPARAMS_CONVERTER, HYPERPARAMS_SAMPLER\n"
        "print(json.dumps({'algos': sorted(ALGOS), 'samplers': sorted(HYPERPARAMS_SAMPLER),\n"
        "    'converters': sorted(HYPERPARAMS_CONVERTER), 'loader': type(rl_zoo3.__loader__).__name__,\n"
        "    'finders': [type(f).__name__ for f in sys.meta_path]}))"
    )
    on = json.loads(python("-c", code, cwd=tmp_path).stdout)
    for key in ("algos", "samplers", "converters"):
        assert set(ZOO_ALGOS) <= set(on[key])
    assert on["loader"] != "_RegisteringLoader" and "ZooFinder" not in on["finders"]  # the hook cleans up after itself
    off = json.loads(python("-c", code, cwd=tmp_path, SB3_T4_NO_ZOO_HOOK="1").stdout)
    assert not set(ZOO_ALGOS) & set(off["algos"] + off["samplers"] + off["converters"])
    assert "sac" in off["algos"] and "ZooFinder" not in off["finders"]


def test_finder_runs_its_callback_once_after_the_package_and_is_idempotent(tmp_path, monkeypatch):
    package = tmp_path / "fake_zoo_package"
    package.mkdir()
    (package / "__init__.py").write_text("VALUE = 42\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    monkeypatch.setattr(sys, "meta_path", [finder for finder in sys.meta_path if not sb3_t4_zoo_hook._is_hook(finder)])
    monkeypatch.setattr(sb3_t4_zoo_hook, "TARGET", "fake_zoo_package")
    calls = []
    monkeypatch.setattr(sb3_t4_zoo_hook, "_register", lambda: calls.append(sys.modules["fake_zoo_package"].VALUE))
    monkeypatch.delenv(sb3_t4_zoo_hook.ENV_VAR, raising=False)

    assert sb3_t4_zoo_hook.install() and sb3_t4_zoo_hook.install()
    assert sum(sb3_t4_zoo_hook._is_hook(finder) for finder in sys.meta_path) == 1
    importlib.invalidate_caches()
    module = importlib.import_module("fake_zoo_package")
    monkeypatch.delitem(sys.modules, "fake_zoo_package")
    assert calls == [42]  # after the package's code ran, once
    assert not any(sb3_t4_zoo_hook._is_hook(finder) for finder in sys.meta_path)
    assert type(module.__loader__).__name__ == "SourceFileLoader" and module.__spec__.loader is module.__loader__

    monkeypatch.setenv(sb3_t4_zoo_hook.ENV_VAR, "1")
    assert not sb3_t4_zoo_hook.install()
    assert not any(sb3_t4_zoo_hook._is_hook(finder) for finder in sys.meta_path)


def test_register_is_idempotent():
    from rl_zoo3.exp_manager import ExperimentManager
    from rl_zoo3.hyperparams_opt import HYPERPARAMS_SAMPLER
    from rl_zoo3.utils import ALGOS

    register()
    register()
    for algo, zoo_algo in ZOO_ALGOS.items():
        assert ALGOS[algo] is zoo_algo.cls
        assert HYPERPARAMS_SAMPLER[algo].__name__ == f"sample_{algo}_params"
    for method in (ExperimentManager.__init__, ExperimentManager._preprocess_action_noise):
        assert not hasattr(method.__wrapped__, "_sb3_t4_zoo_patch")  # wrapped once


# ---------------------------------------------------------------------------------- packaged YAML


@pytest.mark.parametrize("algo", CONTINUOUS)
def test_packaged_yaml_has_the_papers_values(algo):
    zoo_algo = ZOO_ALGOS[algo]
    path = hyperparams_path(algo)
    text = path.read_text()
    config = yaml.safe_load(text)
    assert set(MUJOCO + OTHER_ENVS) <= set(config)
    paper = dict(
        learning_rate=1e-3,
        batch_size=100,
        buffer_size=1_000_000,
        gamma=0.99,
        tau=0.005,
        learning_starts=10_000,
        train_freq=1,
        gradient_steps=1,
        policy_kwargs="dict(net_arch=[256, 256])",
        cap_length=5,
        lambda_=0.7,
    )
    if zoo_algo.backbone == "sac":
        paper["ent_coef"] = "auto_0.2"
        assert "starting at 0.2" in next(line for line in text.splitlines() if "ent_coef" in line)
    else:
        paper.update(policy_delay=2, target_policy_noise=0.2, target_noise_clip=0.5, noise_type="normal", noise_std=0.1)
    for env_id in MUJOCO:
        for key, value in paper.items():
            assert config[env_id][key] == value, (env_id, key)
        assert isinstance(config[env_id]["buffer_size"], int)
    for env_id in MUJOCO + OTHER_ENVS:
        assert config[env_id]["operator"] == zoo_algo.operator
        assert "operator_kwargs" not in config[env_id]  # T4 with its default proxy; another operator: -params operator
        assert config[env_id]["chunk_length"] == 1  # independent segments unless the user asks for chunks
        assert "n_timesteps" in config[env_id] and config[env_id]["policy"] == "MlpPolicy"
    if zoo_algo.operator == "t4":  # T4's own option is shown where it would be set
        assert "# operator_kwargs: {disagreement: 'coupling'}" in text


@pytest.mark.parametrize("algo", DISCRETE)
def test_discrete_yaml_is_the_zoos_plus_the_trace_parameters(algo):
    """Every entry of ``dqn_*.yml``/``qrdqn_*.yml`` is the zoo's own ``dqn.yml``/``qrdqn.yml`` one plus K=5 and lambda."""
    zoo_algo = ZOO_ALGOS[algo]
    config, zoo_config = yaml.safe_load(hyperparams_path(algo).read_text()), zoo_yaml(zoo_algo.backbone)
    assert set(config) == {"atari", "default", *ATARI, *CLASSIC_CONTROL}
    for env_id, entry in config.items():
        zoo_entry = zoo_config["atari" if env_id in ATARI else env_id]
        assert {key: value for key, value in entry.items() if key not in TRACE_KEYS} == zoo_entry, env_id
        assert entry["operator"] == zoo_algo.operator
        if env_id == "default":
            continue
        assert entry["cap_length"] == 5
        assert entry["lambda_"] == (1.0 if env_id in ("atari", *ATARI) else 0.7), env_id  # Atari: the paper's D.2
        assert "operator_kwargs" not in entry
    for env_id in ("atari", *ATARI):
        assert config[env_id]["policy"] == "CnnPolicy" and config[env_id]["frame_stack"] == 4
        assert config[env_id]["env_wrapper"] == ["stable_baselines3.common.atari_wrappers.AtariWrapper"]


def zoo_yaml(backbone: str) -> dict:
    """RL Zoo's own ``hyperparams/<backbone>.yml``."""
    return yaml.safe_load(
        (Path(importlib.import_module("rl_zoo3").__file__).parent / "hyperparams" / f"{backbone}.yml").read_text()
    )


def check_zoos_entries_plus_trace(algo: str, mujoco: tuple[str, ...]) -> tuple[dict, dict]:
    """
    Every entry of ``algo``'s YAML is the zoo's own one of its backbone (the MuJoCo -v4 entries as -v5) plus the
    operator, K = 5, lambda 0.7 and C = 1, without gSDE; T4's YAML shows its option where it would be set. Its entries
    and the zoo's.
    """
    zoo_algo = ZOO_ALGOS[algo]
    text = hyperparams_path(algo).read_text()
    config, zoo_config = yaml.safe_load(text), zoo_yaml(zoo_algo.backbone)
    for env_id, entry in config.items():
        zoo_entry = zoo_config[env_id.replace("-v5", "-v4") if env_id in mujoco else env_id]
        assert {key: value for key, value in entry.items() if key not in TRACE_KEYS} == zoo_entry, env_id
        assert (entry["operator"], entry["cap_length"], entry["lambda_"]) == (zoo_algo.operator, 5, 0.7), env_id
        assert entry["chunk_length"] == 1, env_id
        assert "operator_kwargs" not in entry and not entry.get("use_sde", False)
    if zoo_algo.operator == "t4":
        assert "# operator_kwargs: {disagreement: 'coupling'}" in text
    return config, zoo_config


@pytest.mark.parametrize("algo", TQC_ALGOS)
def test_tqc_yaml_is_the_zoos_plus_the_trace_parameters(algo):
    """Every entry of ``tqc_*.yml`` is the zoo's own ``tqc.yml`` one (its MuJoCo -v4 entries as -v5) plus K=5 and lambda."""
    mujoco = (*MUJOCO, "Swimmer-v5")
    config, _ = check_zoos_entries_plus_trace(algo, mujoco)
    assert set(config) == {*mujoco, "Pendulum-v1", "LunarLanderContinuous-v3", "BipedalWalkerHardcore-v3", "default"}
    assert config["Hopper-v5"]["top_quantiles_to_drop_per_net"] == 5 and config["Swimmer-v5"]["gamma"] == 0.999


@pytest.mark.parametrize("algo", CROSSQ_ALGOS)
def test_crossq_yaml_is_the_zoos_plus_the_trace_parameters(algo):
    """Every entry of ``crossq_*.yml`` is the zoo's own ``crossq.yml`` one (its MuJoCo -v4 entries as -v5), gSDE aside."""
    mujoco = (*MUJOCO, "HumanoidStandup-v5", "Swimmer-v5")
    config, zoo_config = check_zoos_entries_plus_trace(algo, mujoco)
    assert set(config) == {*mujoco, "Pendulum-v1", "LunarLanderContinuous-v3", "BipedalWalker-v3", "default"}
    left_out = {env_id for env_id, entry in zoo_config.items() if env_id.replace("-v4", "-v5") not in config}
    assert left_out and all(zoo_config[env_id].get("use_sde") for env_id in left_out)  # only gSDE's entries
    walker = config["Walker2d-v5"]
    assert walker["policy_kwargs"] == "dict(net_arch=dict(pi=[256, 256], qf=[2048, 2048]))" and walker["policy_delay"] == 3


def test_yaml_lookup_defaults_to_the_package_and_conf_wins(tmp_path):
    from rl_zoo3.exp_manager import ExperimentManager

    for algo in ZOO_ALGOS:
        manager = ExperimentManager(argparse.Namespace(), algo, "Pendulum-v1", str(tmp_path))
        assert manager.config == str(hyperparams_path(algo)) and Path(manager.config).is_file()
    explicit = str(tmp_path / "mine.yml")
    assert ExperimentManager(argparse.Namespace(), "sac_t4", "Pendulum-v1", str(tmp_path), config=explicit).config == explicit
    assert Path(ExperimentManager(argparse.Namespace(), "sac", "Pendulum-v1", str(tmp_path)).config).parent.parent.name == (
        "rl_zoo3"
    )


def test_one_copy_of_the_yaml():
    """A wheel holds ``sb3_t4/hyperparams``, a checkout ``hyperparams/``; where both exist they are identical."""
    packaged = Path(sb3_t4.__file__).resolve().parent / "hyperparams"
    checkout = Path(sb3_t4.__file__).resolve().parent.parent / "hyperparams"
    assert hyperparams_dir() == (packaged if packaged.is_dir() else checkout)
    assert sorted(path.name for path in hyperparams_dir().glob("*.yml")) == sorted(f"{algo}.yml" for algo in ZOO_ALGOS)
    if packaged.is_dir() and checkout.is_dir():
        for path in checkout.glob("*.yml"):
            assert (packaged / path.name).read_text() == path.read_text(), path.name


def test_trial_without_noise_means_no_noise():
    from rl_zoo3.exp_manager import ExperimentManager
    from stable_baselines3.common.env_util import make_vec_env

    manager = ExperimentManager(argparse.Namespace(), "td3_t4", "Pendulum-v1", "unused")
    env = make_vec_env("Pendulum-v1")
    hyperparams = manager._preprocess_action_noise({"noise_type": None, "noise_std": 0.3, "gamma": 0.9}, {}, env)
    assert hyperparams == {"action_noise": None, "gamma": 0.9}
    hyperparams = manager._preprocess_action_noise({"noise_type": "normal", "noise_std": 0.3}, {}, env)
    assert hyperparams["action_noise"]._sigma == pytest.approx(np.array([0.3]))


# ---------------------------------------------------------------------------------- Optuna samplers


@pytest.mark.parametrize("algo", sorted(ZOO_ALGOS))
def test_sampler_extends_the_zoos_and_the_converter_replays_it(algo):
    from rl_zoo3.hyperparams_opt import HYPERPARAMS_CONVERTER, HYPERPARAMS_SAMPLER

    zoo_algo = ZOO_ALGOS[algo]
    study = optuna.create_study(sampler=optuna.samplers.RandomSampler(seed=0), direction="maximize")
    trial = study.ask()
    sampled = HYPERPARAMS_SAMPLER[algo](trial, 1, 1, {"using_her_replay_buffer": False, "her_kwargs": {}})
    backbone_trial = optuna.create_study(sampler=optuna.samplers.RandomSampler(seed=0)).ask()
    backbone = HYPERPARAMS_SAMPLER[zoo_algo.backbone](
        backbone_trial, 1, 1, {"using_her_replay_buffer": False, "her_kwargs": {}}
    )
    expected = {"cap_length"} | ({"lambda_"} if zoo_algo.operator != "nstep" else set())
    t4 = zoo_algo.operator == "t4"  # T4's proxy: a categorical stored as "disagreement", passed in operator_kwargs
    assert set(sampled) == set(backbone) | expected | ({"operator_kwargs"} if t4 else set())
    assert set(trial.params) == set(backbone_trial.params) | expected | ({"disagreement"} if t4 else set())
    if t4:
        assert sampled["operator_kwargs"] == {"disagreement": trial.params["disagreement"]}
    assert 2 <= sampled["cap_length"] <= 10 and 0.0 <= sampled.get("lambda_", 0.5) <= 1.0

    converted = HYPERPARAMS_CONVERTER[algo](trial.params)  # what --trial-id applies
    for key, value in sampled.items():
        if key != "action_noise":
            assert converted[key] == value, key
    model = zoo_algo.cls("MlpPolicy", env_of(algo), buffer_size=1_000, device="cpu", **sampled)
    assert model.trace_operator.name == zoo_algo.operator and model.cap_length == sampled["cap_length"]
    if zoo_algo.backbone == "qrdqn":  # the zoo's QR-DQN sampler: the DQN one plus n_quantiles
        assert model.policy.n_quantiles == trial.params["n_quantiles"]
    if zoo_algo.backbone == "tqc":  # the zoo's TQC sampler: the SAC one plus n_quantiles and the quantiles dropped
        assert model.critic.n_quantiles == trial.params["n_quantiles"]
        assert model.top_quantiles_to_drop_per_net == trial.params["top_quantiles_to_drop_per_net"]


def test_fixed_operator_baselines_refuse_another_operator():
    with pytest.raises(ValueError, match="sac_nstep fixes operator='nstep'"):
        SACNStep("MlpPolicy", "Pendulum-v1", operator="t4")
    assert TD3Retrace("MlpPolicy", "Pendulum-v1", buffer_size=1_000).trace_operator.name == "retrace"
    with pytest.raises(ValueError, match=r"qrdqn_nstep fixes operator='nstep'.*qrdqn_t4"):
        QRDQNNStep("MlpPolicy", "CartPole-v1", operator="retrace")
    assert DQNPengQLambda("MlpPolicy", "CartPole-v1", buffer_size=1_000).trace_operator.name == "pql"


# ---------------------------------------------------------------------------------- the literal zoo commands


@pytest.mark.parametrize("algo", CONTINUOUS)
def test_zoo_train_then_enjoy(algo, tmp_path):
    """``python -m rl_zoo3.train --algo ALGO`` leaves a model that ``python -m rl_zoo3.enjoy`` loads."""
    params = trace_params(algo)
    command = f"-m rl_zoo3.train --algo {algo} --env Pendulum-v1 -n 200 --seed 0 -f logs --eval-freq -1 -params"
    python(*command.split(), LEARNING_STARTS, TINY_NET, *as_cli(params), cwd=tmp_path)
    run = run_dir(tmp_path / "logs", algo, "Pendulum-v1")
    check_model(run / "Pendulum-v1.zip", algo, ZOO_ALGOS[algo].operator, params)
    assert saved_config(run, "Pendulum-v1")["operator"] == ZOO_ALGOS[algo].operator
    enjoyed = python(*f"-m rl_zoo3.enjoy --algo {algo} --env Pendulum-v1 -f logs/ --no-render -n 200".split(), cwd=tmp_path)
    assert "Episode Reward" in enjoyed.stdout


def train_then_enjoy_all(algos: list[str], env_id: str, small: list[str], enjoy_steps: int, cwd: Path) -> dict:
    """
    ``rl_zoo3.train`` of every algo on ``env_id`` at once (to save time), each with ``small`` and its
    :func:`trace_params`; each saved model has them and its operator, and ``rl_zoo3.enjoy`` loads it and plays
    ``enjoy_steps`` steps. The loaded models and saved configs, by algo.
    """
    command = f"-m rl_zoo3.train --env {env_id} -n 200 --seed 0 -f logs --eval-freq -1 --algo"
    python_concurrently(*[[*command.split(), algo, "-params", *small, *as_cli(trace_params(algo))] for algo in algos], cwd=cwd)
    trained = {}
    for algo in algos:
        run = run_dir(cwd / "logs", algo, env_id)
        config = saved_config(run, env_id)
        assert config["operator"] == ZOO_ALGOS[algo].operator
        trained[algo] = check_model(run / f"{env_id}.zip", algo, ZOO_ALGOS[algo].operator, trace_params(algo)), config
    command = f"-m rl_zoo3.enjoy --env {env_id} -f logs/ --no-render -n {enjoy_steps} --algo"
    for algo, enjoyed in zip(algos, python_concurrently(*[[*command.split(), algo] for algo in algos], cwd=cwd), strict=True):
        assert f"Loading {Path('logs') / algo / f'{env_id}_1' / f'{env_id}.zip'}" in enjoyed
        assert "Episode Reward" in enjoyed
    return trained


@pytest.mark.parametrize("backbone", ["dqn", "qrdqn"])
def test_discrete_zoo_train_then_enjoy(backbone, tmp_path):
    """The same for ``<backbone>_t4``, ``_nstep``, ``_pql``, ``_retrace`` on CartPole-v1, the four at once (to save time)."""
    algos = [algo for algo in DISCRETE if ZOO_ALGOS[algo].backbone == backbone]
    # the YAML's train_freq 256 / gradient_steps 128 would be 128 updates of a [256, 256] network: smaller here
    small = [LEARNING_STARTS.replace("100", "50"), TINY_NET, "train_freq:50", "gradient_steps:2", "batch_size:16"]
    # CartPole-v1 truncates at 500 steps: 500 enjoyed steps end at least one episode
    for model, _ in train_then_enjoy_all(algos, "CartPole-v1", small, 500, tmp_path).values():
        assert model._n_updates > 0 and model.exploration_final_eps == 0.04  # trained; the YAML's other keys kept


def test_tqc_zoo_train_then_enjoy(tmp_path):
    """``tqc_t4``, ``tqc_nstep``, ``tqc_pql``, ``tqc_retrace`` on Pendulum-v1, the four at once (to save time)."""
    small = [LEARNING_STARTS, TINY_NET.replace("[32]", "[32], n_quantiles=5"), "batch_size:32"]
    for model, config in train_then_enjoy_all(TQC_ALGOS, "Pendulum-v1", small, 200, tmp_path).values():
        assert model._n_updates > 0 and model.critic.n_quantiles == 5
        assert config["learning_rate"] == 1e-3  # the YAML's other keys


def test_crossq_zoo_train_then_enjoy(tmp_path):
    """``crossq_t4``, ``crossq_nstep``, ``crossq_pql``, ``crossq_retrace`` on Pendulum-v1, the four at once."""
    small = [LEARNING_STARTS, TINY_NET, "batch_size:32"]
    for model, _ in train_then_enjoy_all(CROSSQ_ALGOS, "Pendulum-v1", small, 200, tmp_path).values():
        assert model._n_updates > 0 and model.policy_delay == 2  # trained; the YAML's other keys kept
        assert model.actor.optimizer.defaults["betas"] == (0.5, 0.999)  # CrossQ's Adam


def test_the_zoos_crossq_gets_a_sampler_in_the_zoos_style():
    """RL Zoo has CrossQ but no CrossQ sampler: the registry's, whose converter replays it, builds sb3-contrib's CrossQ."""
    from rl_zoo3.hyperparams_opt import HYPERPARAMS_CONVERTER, HYPERPARAMS_SAMPLER
    from sb3_contrib import CrossQ

    from sb3_t4.zoo.samplers import CROSSQ_NET_ARCH

    register()
    study = optuna.create_study(sampler=optuna.samplers.RandomSampler(seed=1))
    widths = set()
    for _ in range(12):
        trial = study.ask()
        sampled = HYPERPARAMS_SAMPLER["crossq"](trial, 1, 1, {"using_her_replay_buffer": False, "her_kwargs": {}})
        assert set(trial.params) == {
            "one_minus_gamma",
            "batch_size_pow",
            "learning_rate",
            "train_freq",
            "policy_delay",
            "net_arch",
        }
        assert sampled == HYPERPARAMS_CONVERTER["crossq"](dict(trial.params))  # what --trial-id replays
        assert sampled["gradient_steps"] == sampled["train_freq"] and 32 <= sampled["batch_size"] <= 1024
        assert sampled["policy_kwargs"]["net_arch"] == CROSSQ_NET_ARCH[trial.params["net_arch"]]
        widths.add(sampled["policy_kwargs"]["net_arch"]["qf"][0])
        study.tell(trial, 0.0)
    assert widths == {256, 1024, 2048}
    model = CrossQ("MlpPolicy", "Pendulum-v1", buffer_size=1_000, device="cpu", **sampled)
    assert model.policy_delay == trial.params["policy_delay"] and model.gamma == pytest.approx(
        1 - trial.params["one_minus_gamma"]
    )


@pytest.mark.slow
def test_atari_pong_train_then_enjoy(tmp_path):
    """
    The Atari YAML, CnnPolicy and the zoo's wrapper; needs ``ale-py`` (whose wheel ships the ROMs) and
    OpenCV, which are not test dependencies: marked slow, so only a full ``pytest`` run on a machine
    with both reaches it.
    """
    pytest.importorskip("ale_py")
    pytest.importorskip("cv2")
    command = "-m rl_zoo3.train --algo dqn_t4 --env PongNoFrameskip-v4 -n 200 --seed 0 -f logs --eval-freq -1 -params"
    python(*command.split(), "learning_starts:50", "buffer_size:1000", cwd=tmp_path)
    run = run_dir(tmp_path / "logs", "dqn_t4", "PongNoFrameskip-v4")
    model = check_model(run / "PongNoFrameskip-v4.zip", "dqn_t4", "t4", {"cap_length": 5, "lambda_": 1.0})
    assert model._n_updates > 0 and model.observation_space.shape == (4, 84, 84)  # 4 stacked 84x84 frames, transposed
    assert type(model.policy).__name__ == "CnnPolicy"
    config = saved_config(run, "PongNoFrameskip-v4")
    assert config["env_wrapper"] == ["stable_baselines3.common.atari_wrappers.AtariWrapper"] and config["frame_stack"] == 4
    enjoyed = python(
        *"-m rl_zoo3.enjoy --algo dqn_t4 --env PongNoFrameskip-v4 -f logs/ --no-render -n 50".split(), cwd=tmp_path
    )
    assert f"Loading {Path('logs') / 'dqn_t4' / 'PongNoFrameskip-v4_1' / 'PongNoFrameskip-v4.zip'}" in enjoyed.stdout


def test_literal_walker2d_train_with_the_usual_flags_then_enjoy(tmp_path):
    command = "-m rl_zoo3.train --algo sac_t4 --env Walker2d-v5 -n 300 --seed 0 -f logs --eval-freq 200 --eval-episodes 2"
    trained = python(
        *command.split(), *"-tb tb --vec-env subproc --progress -params".split(), LEARNING_STARTS, TINY_NET, cwd=tmp_path
    )
    assert f"Loading hyperparameters from: {hyperparams_path('sac_t4')}" in trained.stdout
    run = run_dir(tmp_path / "logs", "sac_t4", "Walker2d-v5")
    for name in ("Walker2d-v5.zip", "best_model.zip", "evaluations.npz"):
        assert (run / name).is_file(), name
    assert list((tmp_path / "tb").rglob("events.out.tfevents.*"))
    config = saved_config(run, "Walker2d-v5")
    assert config["batch_size"] == 100 and config["ent_coef"] == "auto_0.2" and config["learning_starts"] == 100
    model = check_model(run / "Walker2d-v5.zip", "sac_t4", "t4", {"cap_length": 5, "lambda_": 0.7, "operator_kwargs": {}})
    assert model.trace_operator.disagreement == "paper"

    enjoyed = python(*"-m rl_zoo3.enjoy --algo sac_t4 --env Walker2d-v5 -f logs/ --no-render".split(), cwd=tmp_path)
    assert f"Loading {Path('logs') / 'sac_t4' / 'Walker2d-v5_1' / 'Walker2d-v5.zip'}" in enjoyed.stdout


def report(log_folder: Path, algo: str) -> list[dict]:
    import csv

    (path,) = (log_folder / algo).glob("report_*.csv")
    assert path.with_suffix(".pkl").is_file()
    with open(path) as file:
        return list(csv.DictReader(file))


@pytest.mark.parametrize(
    "algo, env_id, learning_starts, zoo_params",
    [
        ("sac_t4", "Pendulum-v1", "100", ("learning_rate", "batch_size_pow")),  # the zoo's own SAC sampler
        ("dqn_t4", "CartPole-v1", "50", ("target_update_interval", "subsample_steps")),  # the zoo's own DQN sampler
    ],
)
def test_literal_optimize_finishes_and_writes_its_report(algo, env_id, learning_starts, zoo_params, tmp_path):
    command = f"-m rl_zoo3.train --algo {algo} --env {env_id} -optimize --n-trials 2 -n 150 -f logs --seed 0 --eval-episodes 1"
    python(*command.split(), "-params", LEARNING_STARTS.replace("100", learning_starts), cwd=tmp_path)
    rows = report(tmp_path / "logs", algo)
    assert len(rows) == 2 and {row["state"] for row in rows} == {"COMPLETE"}
    for row in rows:
        assert 0.0 <= float(row["params_lambda_"]) <= 1.0
        assert 2 <= int(row["params_cap_length"]) <= 10 and row["params_disagreement"] in ("paper", "coupling")
        assert all(row[f"params_{name}"] for name in zoo_params)


def test_two_workers_share_one_study_and_trial_id_replays_a_trial(tmp_path):
    storage, study_name = f"sqlite:///{tmp_path / 'study.db'}", "td3_t4-pendulum"
    optuna.create_study(storage=storage, study_name=study_name, direction="maximize")  # once, before the workers
    shared = f"--storage {storage} --study-name {study_name} -params {LEARNING_STARTS}"
    command = f"-m rl_zoo3.train --algo td3_t4 --env Pendulum-v1 -optimize --n-trials 2 -n 150 --eval-episodes 1 {shared}"
    workers = [
        subprocess.Popen(
            [sys.executable, *command.split(), "-f", f"logs_{worker}", "--seed", str(worker)],
            cwd=tmp_path,
            env=zoo_env(),
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
        )
        for worker in (1, 2)
    ]
    outputs = [worker.communicate(timeout=TIMEOUT)[0] for worker in workers]
    assert [worker.returncode for worker in workers] == [0, 0], "\n".join(output[-3000:] for output in outputs)
    trials = optuna.load_study(storage=storage, study_name=study_name).trials
    assert sorted(trial.number for trial in trials) == [0, 1, 2, 3]
    assert all(trial.state.is_finished() for trial in trials)
    assert {"lambda_", "cap_length", "disagreement", "noise_type"} <= set(trials[1].params)

    command = f"-m rl_zoo3.train --algo td3_t4 --env Pendulum-v1 --trial-id 1 -n 150 -f logs_trial --eval-freq -1 {shared}"
    python(*command.split(), cwd=tmp_path)
    run = run_dir(tmp_path / "logs_trial", "td3_t4", "Pendulum-v1")
    config = saved_config(run, "Pendulum-v1")
    for key in ("lambda_", "cap_length"):
        assert config[key] == trials[1].params[key], key
    assert config["operator_kwargs"] == {"disagreement": trials[1].params["disagreement"]}
    check_model(run / "Pendulum-v1.zip", "td3_t4", "t4", {key: trials[1].params[key] for key in ("lambda_", "cap_length")})


def test_explicit_route_without_the_hook(tmp_path):
    off = {sb3_t4_zoo_hook.ENV_VAR: "1"}
    refused = python("-m", "rl_zoo3.train", "--algo", "sac_t4", "--env", "Pendulum-v1", cwd=tmp_path, check=False, **off)
    assert refused.returncode == 2 and "invalid choice: 'sac_t4'" in refused.stderr
    params = {"operator": "retrace", "lambda_": 0.9}
    command = "--algo sac_t4 --env Pendulum-v1 -n 200 -f logs --eval-freq -1 -params"
    python(
        str(REPO / "zoo_scripts" / "train.py"),
        *command.split(),
        LEARNING_STARTS,
        TINY_NET,
        *as_cli(params),
        cwd=tmp_path,
        **off,
    )
    check_model(run_dir(tmp_path / "logs", "sac_t4", "Pendulum-v1") / "Pendulum-v1.zip", "sac_t4", "retrace", params)
    command = "--algo sac_t4 --env Pendulum-v1 -f logs/ --no-render -n 200"
    enjoyed = python(str(REPO / "zoo_scripts" / "enjoy.py"), *command.split(), cwd=tmp_path, **off)
    assert "Episode Reward" in enjoyed.stdout
