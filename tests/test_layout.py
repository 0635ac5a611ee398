"""The package layout: old module paths, models and buffers saved before the move, and one place per operator."""

from __future__ import annotations

import importlib
import warnings
from pathlib import Path

import gymnasium as gym
import numpy as np
import optuna
import pytest
import torch as th

from sb3_t4 import DQNMultiStep, SACMultiStep, SequenceReplayBuffer
from sb3_t4.operators import OPERATORS, TraceOperator, Traces, later_valid, register_operator

FIXTURES = Path(__file__).resolve().parent / "fixtures"

OLD_PATHS = {
    "sb3_t4.behaviour": ("clipped_gaussian_log_prob", "sb3_t4.densities"),
    "sb3_t4.common": ("MultiStepMixin", "sb3_t4.algorithms.base"),
    "sb3_t4.discrete": ("DiscreteMultiStepMixin", "sb3_t4.algorithms.discrete"),
    "sb3_t4.sac_multistep": ("SACMultiStep", "sb3_t4.algorithms.sac"),
    "sb3_t4.td3_multistep": ("TD3MultiStep", "sb3_t4.algorithms.td3"),
    "sb3_t4.dqn_multistep": ("DQNMultiStep", "sb3_t4.algorithms.dqn"),
    "sb3_t4.qrdqn_multistep": ("QRDQNMultiStep", "sb3_t4.algorithms.qrdqn"),
}


@pytest.mark.parametrize("old", sorted(OLD_PATHS))
def test_old_module_paths_still_import_the_same_objects(old):
    name, new = OLD_PATHS[old]
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        module = importlib.reload(importlib.import_module(old))
    assert any(issubclass(w.category, DeprecationWarning) and new.split(".")[-1] in str(w.message) for w in caught)
    assert getattr(module, name) is getattr(importlib.import_module(new), name)


@pytest.mark.parametrize(
    ("cls", "stem", "env_id"), [(SACMultiStep, "sac_t4", "Pendulum-v1"), (DQNMultiStep, "dqn_retrace", "CartPole-v1")]
)
def test_model_and_buffer_saved_by_0_1_0_load_and_train(cls, stem, env_id):
    model = cls.load(FIXTURES / f"{stem}_0.1.0.zip", env=gym.make(env_id), device="cpu")
    model.load_replay_buffer(FIXTURES / f"{stem}_0.1.0_buffer.pkl")
    buffer = model.replay_buffer
    assert isinstance(buffer, SequenceReplayBuffer) and buffer.segment_length == model.cap_length
    assert buffer.pos == 40 and np.isfinite(buffer.log_probs[:40]).all()
    before = [p.detach().clone() for p in model.policy.parameters()]
    model.learn(20, reset_num_timesteps=False)
    after = list(model.policy.parameters())
    assert any(not th.equal(a, b) for a, b in zip(before, after, strict=True))
    assert buffer.pos == 60


class _TreeBackup(TraceOperator):
    """Tree backup (Precup et al., 2000): ``c_j = lambda pi(a_j | s_j)``."""

    reads = frozenset({"rewards", "terminations", "mask", "next_values", "q_taken", "log_pi"})
    label = "TB"
    order = 35

    def traces(self, mask, log_pi=None, log_mu=None, uniform=None, generator=None) -> Traces:
        coefs = self.lambda_ * th.exp(th.clamp(log_pi, max=0.0))
        return Traces(th.where(later_valid(mask), coefs, th.zeros_like(coefs)))


@pytest.fixture
def tree_backup():
    import sb3_t4.zoo

    sb3_t4.zoo.register()  # the zoo is already integrated when the operator is registered
    register_operator("tree_backup")(_TreeBackup)
    yield "tree_backup"
    del OPERATORS["tree_backup"]
    from rl_zoo3 import hyperparams_opt, utils

    for table in (utils.ALGOS, hyperparams_opt.HYPERPARAMS_SAMPLER, hyperparams_opt.HYPERPARAMS_CONVERTER):
        for backbone in ("sac", "td3", "dqn", "qrdqn"):
            table.pop(f"{backbone}_tree_backup", None)


def test_a_registered_operator_reaches_the_zoo_the_sampler_and_the_presets(tree_backup):
    import yaml
    from rl_zoo3 import hyperparams_opt, utils

    from sb3_t4.experiments.presets import get_preset
    from sb3_t4.zoo import ZOO_ALGOS, hyperparams_path

    # the zoo: one algorithm per backbone, with the operator fixed
    for backbone in ("sac", "td3", "dqn", "qrdqn"):
        algo = f"{backbone}_tree_backup"
        assert ZOO_ALGOS[algo].operator == "tree_backup" and utils.ALGOS[algo] is ZOO_ALGOS[algo].cls
    cls = utils.ALGOS["sac_tree_backup"]
    model = cls("MlpPolicy", "Pendulum-v1", buffer_size=64, learning_starts=8, batch_size=4, policy_kwargs=dict(net_arch=[8]))
    assert isinstance(model.trace_operator, _TreeBackup)
    model.learn(24)
    with pytest.raises(ValueError, match="fixes operator='tree_backup'"):
        cls("MlpPolicy", "Pendulum-v1", operator="t4")
    # its YAML: sac_t4's with the operator replaced and no disagreement
    config = yaml.safe_load(hyperparams_path("sac_tree_backup").read_text())
    assert config["Hopper-v5"]["operator"] == "tree_backup" and "disagreement" not in config["Hopper-v5"]
    assert config["Hopper-v5"]["lambda_"] == 0.7
    # the sampler: the zoo's SAC parameters, cap_length and lambda_ (uses_lambda), no disagreement
    sampler = hyperparams_opt.HYPERPARAMS_SAMPLER["sac_tree_backup"]
    study = optuna.create_study()
    trial = study.ask()
    params = sampler(trial, 1, 1, {"using_her_replay_buffer": False})
    assert {"cap_length", "lambda_", "learning_rate"} <= set(params) and "disagreement" not in params
    # a preset with every operator: ordered by `order` (35: between Retrace and T4), labelled by `label`
    quick = get_preset("quick")
    names = [variant.name for variant in quick.variants]
    assert names.index("sac_retrace") < names.index("sac_tree_backup") < names.index("sac_t4")
    assert quick.variant("sac_tree_backup").label == "SAC-TB" and "sac_tree_backup" in quick.baselines
