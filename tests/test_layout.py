"""The package layout: old module paths, models and buffers saved by 0.1.0, and one place per operator."""

from __future__ import annotations

import importlib
import inspect
import subprocess
import sys
from pathlib import Path

import gymnasium as gym
import numpy as np
import optuna
import pytest
import torch as th
from conftest import zoo_env

from sb3_t4 import DQNMultiStep, SACMultiStep, SequenceReplayBuffer
from sb3_t4.algorithms.backbones import BACKBONES as REGISTRY
from sb3_t4.algorithms.backbones import backbone_of
from sb3_t4.operators import OPERATORS, TraceOperator, Traces, later_valid, register_operator
from sb3_t4.zoo.algorithms import BACKBONES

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
def test_old_module_paths_are_gone_and_the_changelog_says_where_they_went(old):
    name, new = OLD_PATHS[old]
    with pytest.raises(ModuleNotFoundError):
        importlib.import_module(old)
    assert hasattr(importlib.import_module(new), name)
    changelog = (Path(__file__).resolve().parent.parent / "CHANGELOG.md").read_text()
    assert f"`{old}`" in changelog and f"`{new}`" in changelog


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
        for backbone in BACKBONES:
            table.pop(f"{backbone}_tree_backup", None)


def test_a_registered_operator_reaches_the_zoo_the_sampler_and_the_presets(tree_backup):
    import yaml
    from rl_zoo3 import hyperparams_opt, utils

    from sb3_t4.experiments.presets import get_preset
    from sb3_t4.zoo import ZOO_ALGOS, hyperparams_path

    # the zoo: one algorithm per backbone, with the operator fixed
    for backbone in BACKBONES:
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


# An operator with an option of its own, in a module of its own: nothing else of the package is edited for it to
# work from Python, from RL Zoo's YAML and from Optuna.
SCALED_MODULE = '''
import torch as th

from sb3_t4.operators import TraceOperator, Traces, later_valid, register_operator


@register_operator("scaled_trace")
class ScaledTrace(TraceOperator):
    """Peng-like traces lambda * scale, corrected as Retrace corrects (reads q_taken)."""

    reads = frozenset({"rewards", "terminations", "mask", "next_values", "q_taken"})
    option_choices = {"scale": (0.25, 0.5)}

    def __init__(self, gamma, lambda_=1.0, scale=0.5):
        super().__init__(gamma, lambda_)
        if not 0.0 < scale <= 1.0:
            raise ValueError(f"scale must be in (0, 1], got {scale}")
        self.scale = float(scale)

    def traces(self, mask, log_pi=None, log_mu=None, uniform=None, generator=None):
        return Traces(later_valid(mask).float() * (self.lambda_ * self.scale))
'''

SCALED_YAML = """
Pendulum-v1:
  policy: MlpPolicy
  n_timesteps: 300
  learning_starts: 100
  batch_size: 16
  buffer_size: 1000
  policy_kwargs: "dict(net_arch=[8])"
  operator: scaled_trace
  cap_length: 3
  lambda_: 1.0
  operator_kwargs: {scale: 0.25}
"""

# Registers the operator, then runs the zoo's own train() (the way zoo_scripts/train.py runs it)
SCALED_TRAIN = """
import sys

import scaled_trace  # noqa: F401
from rl_zoo3.train import train

sys.argv = ["train.py", *sys.argv[1:]]
train()
"""


@pytest.fixture
def scaled_trace(tmp_path, monkeypatch):
    (tmp_path / "scaled_trace.py").write_text(SCALED_MODULE)
    monkeypatch.syspath_prepend(str(tmp_path))
    import sb3_t4.zoo

    sb3_t4.zoo.register()
    module = importlib.import_module("scaled_trace")
    yield module.ScaledTrace
    del OPERATORS["scaled_trace"]
    sys.modules.pop("scaled_trace", None)
    from rl_zoo3 import hyperparams_opt, utils

    for table in (utils.ALGOS, hyperparams_opt.HYPERPARAMS_SAMPLER, hyperparams_opt.HYPERPARAMS_CONVERTER):
        for backbone in BACKBONES:
            table.pop(f"{backbone}_scaled_trace", None)


def test_an_operator_with_an_option_of_its_own_from_python_the_zoo_yaml_and_optuna(scaled_trace, tmp_path):
    from rl_zoo3 import hyperparams_opt

    # Python: the option through operator_kwargs, validated by the operator, kept on save and load
    model = SACMultiStep(
        "MlpPolicy",
        "Pendulum-v1",
        operator="scaled_trace",
        lambda_=1.0,
        operator_kwargs=dict(scale=0.25),
        buffer_size=500,
        learning_starts=40,
        batch_size=16,
        policy_kwargs=dict(net_arch=[8]),
    )
    model.learn(80)
    assert model.trace_operator.scale == 0.25
    assert model.logger.name_to_value["train/trace_coef"] == pytest.approx(0.25)
    model.save(tmp_path / "scaled")
    assert SACMultiStep.load(tmp_path / "scaled").trace_operator.scale == 0.25
    with pytest.raises(ValueError, match=r"scale must be in \(0, 1\], got 2"):
        SACMultiStep("MlpPolicy", "Pendulum-v1", operator="scaled_trace", operator_kwargs=dict(scale=2.0))
    with pytest.raises(ValueError, match=r"'scaled_trace' does not take 'disagreement' \(its options are \['scale'\]\)"):
        SACMultiStep("MlpPolicy", "Pendulum-v1", operator="scaled_trace", operator_kwargs=dict(disagreement="paper"))

    # Optuna: the zoo's SAC space, the trace parameters and the option's choices; --trial-id's converter replays it
    sampler = hyperparams_opt.HYPERPARAMS_SAMPLER["sac_scaled_trace"]
    trial = optuna.create_study().ask()
    params = sampler(trial, 1, 1, {"using_her_replay_buffer": False})
    assert {"cap_length", "lambda_", "learning_rate"} <= set(params)
    assert set(params["operator_kwargs"]) == {"scale"} and params["operator_kwargs"]["scale"] in (0.25, 0.5)
    converted = hyperparams_opt.HYPERPARAMS_CONVERTER["sac_scaled_trace"](dict(trial.params))
    assert converted["operator_kwargs"] == params["operator_kwargs"] and "scale" not in converted

    # RL Zoo: the option in a YAML entry of the generated algorithm, the literal train() of the zoo
    (tmp_path / "scaled.yml").write_text(SCALED_YAML)
    (tmp_path / "train_scaled.py").write_text(SCALED_TRAIN)
    command = "train_scaled.py --algo sac_scaled_trace --env Pendulum-v1 -conf scaled.yml --seed 0 -f logs --eval-freq -1"
    result = subprocess.run(
        [sys.executable, *command.split()], cwd=tmp_path, env=zoo_env(), capture_output=True, text=True, timeout=300
    )
    assert result.returncode == 0, result.stderr[-3000:]
    trained = SACMultiStep.load(tmp_path / "logs" / "sac_scaled_trace" / "Pendulum-v1_1" / "Pendulum-v1.zip")
    assert type(trained.trace_operator).__name__ == "ScaledTrace" and trained.trace_operator.scale == 0.25
    assert trained.operator_kwargs == {"scale": 0.25} and trained.cap_length == 3


# ---------------------------------------------------------------------------------- the import graph

PACKAGE = Path(__file__).resolve().parent.parent / "sb3_t4"


def _module_name(path: Path) -> str:
    parts = path.relative_to(PACKAGE.parent).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _module_imports(path: Path) -> list[tuple[str, list[str]]]:
    """``(module, names)`` of every ``sb3_t4`` import at module level (``if TYPE_CHECKING:`` blocks included)."""
    import ast

    tree = ast.parse(path.read_text())
    found: list[tuple[str, list[str]]] = []
    nodes = list(tree.body)
    while nodes:
        node = nodes.pop()
        if isinstance(node, ast.If | ast.Try):
            nodes.extend([*node.body, *getattr(node, "orelse", []), *getattr(node, "finalbody", [])])
            for handler in getattr(node, "handlers", []):
                nodes.extend(handler.body)
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0 and node.module.startswith("sb3_t4"):
            found.append((node.module, [alias.name for alias in node.names]))
        elif isinstance(node, ast.Import):
            found.extend((alias.name, []) for alias in node.names if alias.name.startswith("sb3_t4"))
    return found


def test_no_import_cycle_and_no_private_name_across_modules():
    modules = {_module_name(path): path for path in PACKAGE.rglob("*.py")}
    graph: dict[str, set[str]] = {}
    private = []
    for name, path in modules.items():
        targets = set()
        for module, names in _module_imports(path):
            # ``from package import submodule`` imports the submodule; any other name comes from ``module`` itself
            submodules = {f"{module}.{n}" for n in names if f"{module}.{n}" in modules}
            if len(submodules) < len(names) or not names:
                submodules.add(module)
            targets |= {target for target in submodules if target in modules and target != name}
            private += [f"{name}: from {module} import {n}" for n in names if n.startswith("_") and not n.startswith("__")]
        graph[name] = targets
    assert not private
    # a package importing its own submodules (its __init__) is not a cycle; any other path back to a module is
    cycles = []
    for start in graph:
        stack = [(start, [start])]
        while stack:
            node, path = stack.pop()
            for target in graph[node]:
                if target == start and not all(start.startswith(f"{p}.") or p == start for p in path):
                    cycles.append(" -> ".join([*path, start]))
                elif target not in path and not start.startswith(f"{target}."):
                    stack.append((target, [*path, target]))
    assert not cycles, cycles[:5]


def test_the_tabular_lab_loads_no_algorithm_and_no_stable_baselines3():
    code = (
        "import sys, sb3_t4.tabular; "
        "print(sorted(m for m in sys.modules if m.startswith(('sb3_t4.algorithms', 'stable_baselines3', 'rl_zoo3'))))"
    )
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, check=True)
    assert result.stdout.strip() == "[]"


def test_the_package_exports_each_name_from_its_home():
    import sb3_t4

    homes = sb3_t4._homes()
    assert set(sb3_t4.__all__) == set(homes) | {"__version__"}
    assert {row.class_name for row in REGISTRY.values()} <= set(homes)  # the backbone classes, from the registry
    for name, home in homes.items():
        assert getattr(sb3_t4, name) is getattr(importlib.import_module(home), name)


# ---------------------------------------------------------------------------------- one place per backbone

REPO = PACKAGE.parent


@pytest.mark.parametrize("name", list(REGISTRY))
def test_a_backbone_is_its_module_and_its_registry_row(name):
    """What lists the backbones reads the registry row; the row's module defines the class, which extends its parent."""
    import sb3_t4
    import sb3_t4.algorithms
    from sb3_t4.zoo import ZOO_ALGOS
    from sb3_t4.zoo.samplers import N_STEPS_BACKBONES

    row = REGISTRY[name]
    cls = row.load()
    parent = row.load_parent()
    assert (cls.__module__, cls.__name__) == (row.module, row.class_name) and cls._backbone is parent
    assert backbone_of(cls) is row and getattr(sb3_t4, row.class_name) is cls
    assert getattr(sb3_t4.algorithms, row.class_name) is cls
    # RL Zoo: the class itself (operator settable) and one class per other operator, named after the label
    assert ZOO_ALGOS[f"{name}_t4"].cls is cls
    for operator, operator_cls in OPERATORS.items():
        if operator not in ("one_step", "t4"):
            zoo_algo = ZOO_ALGOS[f"{name}_{operator}"]
            assert zoo_algo.backbone == name and zoo_algo.cls.__name__ == f"{row.label}{operator_cls.__name__}"
            assert issubclass(zoo_algo.cls, cls)
        if operator != "one_step":  # the packaged YAML of the built-in operators
            assert (REPO / "hyperparams" / f"{name}_{operator}.yml").is_file()
    # the trace-only search space's n-step baselines: SB3's n_steps of the parent
    assert (name in N_STEPS_BACKBONES) == row.n_steps_baseline
    assert not row.n_steps_baseline or "n_steps" in inspect.signature(parent).parameters
    # where the parent updates its target networks (ParallelTrainCallback trains the ones updated in train)
    assert row.target_update in ("train", "on_step", None) and row.parallel_training == (row.target_update != "on_step")
    # its documentation page, which the algorithms' index lists from the registry
    page = (REPO / "docs" / "algorithms" / f"{name}.rst").read_text()
    assert f".. autoclass:: sb3_t4.{row.class_name}" in page


def _named_in_code(path: Path, names: set[str]) -> list[str]:
    """The names of ``names`` that ``path`` uses as an identifier, an import or a string (docstrings aside)."""
    import ast

    tree = ast.parse(path.read_text())
    docstrings = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Module | ast.ClassDef | ast.FunctionDef | ast.AsyncFunctionDef) and node.body:
            first = node.body[0]
            if isinstance(first, ast.Expr) and isinstance(first.value, ast.Constant):
                docstrings.add(id(first.value))
    found = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Constant) and isinstance(node.value, str) and id(node) not in docstrings:
            found.append(node.value)
        elif isinstance(node, ast.Name):
            found.append(node.id)
        elif isinstance(node, ast.Attribute):
            found.append(node.attr)
        elif isinstance(node, ast.alias):
            found.append(node.name.rsplit(".", 1)[-1])
    return sorted({name for name in found if name in names})


def test_no_module_lists_the_backbones_but_the_registry():
    """
    Outside the registry and each backbone's own module, the package names no backbone (its class, zoo name or
    parent): what needs the backbones reads the registry. The experiments (which backbones a preset compares) and the
    ``python -m sb3_t4`` demo (SAC) choose theirs.
    """
    names = {name for row in REGISTRY.values() for name in (row.name, row.class_name, row.label)}
    allowed = {PACKAGE / "algorithms" / "backbones.py", PACKAGE / "__main__.py"}
    allowed |= {PACKAGE / "algorithms" / f"{row.name}.py" for row in REGISTRY.values()}
    offenders = {}
    for path in PACKAGE.rglob("*.py"):
        if path in allowed or (PACKAGE / "experiments") in path.parents:
            continue
        own = _named_in_code(path, names)
        if own:
            offenders[path.relative_to(PACKAGE).as_posix()] = own
    assert not offenders
