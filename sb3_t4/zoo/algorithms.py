"""
The RL Zoo algorithms of sb3_t4, generated from the backbone registry and the registered operators.

For every backbone of :data:`~sb3_t4.algorithms.backbones.BACKBONES` (``sac``, ``td3``, ``tqc``, ``dqn``, ``qrdqn``)
and every registered operator ``op``:

- ``<backbone>_t4``: the backbone's multi-step class itself (:class:`~sb3_t4.SACMultiStep`, ...), whose
  ``operator`` stays settable (default ``"t4"``);
- ``<backbone>_<op>`` for every other operator but ``one_step`` (the zoo's own algorithm of each backbone, ``sac``,
  ``td3``, ..., is the one-step baseline): a subclass with ``operator`` fixed to ``op`` (``SACPengQLambda``,
  ``TD3Retrace``, ...), named ``<label><OperatorClass>`` after the backbone's ``label``.

An operator registered later (:func:`sb3_t4.operators.register_operator`) gets its zoo algorithms, YAML
(derived from ``<backbone>_t4.yml``), sampler and converter with no other edit.
"""

from __future__ import annotations

import functools
import inspect
import tempfile
from collections.abc import Mapping
from pathlib import Path
from typing import Any, NamedTuple

import yaml

from sb3_t4.algorithms.backbones import BACKBONES, Backbone
from sb3_t4.algorithms.base import MultiStepMixin
from sb3_t4.operators import OPERATORS, TraceOperator, operator_class, operator_order
from sb3_t4.registry import RegistryView

__all__ = [
    "BACKBONES",
    "ZOO_ALGOS",
    "Backbone",
    "ZooAlgo",
    "fixed_operator_class",
    "hyperparams_dir",
    "hyperparams_path",
    "zoo_algos",
]


#: The operator of the ``<backbone>_t4`` zoo algorithms (the backbone class itself, operator settable).
MAIN_OPERATOR = "t4"


class ZooAlgo(NamedTuple):
    """One RL Zoo algorithm: its class, the zoo backbone whose sampler/converter it extends, its default operator."""

    cls: type[MultiStepMixin]
    backbone: str
    operator: str


def _check_fixed(algo: str, fixed: str, operator: str | TraceOperator) -> str | TraceOperator:
    if operator_class(operator) is not OPERATORS[fixed]:
        raise ValueError(
            f"{algo} fixes operator={fixed!r}, got {operator!r}; for another operator use "
            f"{algo.split('_')[0]}_{MAIN_OPERATOR} with operator=... (in RL Zoo: -params operator:\"'name'\")"
        )
    return operator


@functools.cache
def _fixed_class(backbone: str, operator: str, operator_cls: type[TraceOperator]) -> type[MultiStepMixin]:
    base = BACKBONES[backbone].load()
    algo = f"{backbone}_{operator}"
    name = f"{BACKBONES[backbone].label}{operator_cls.__name__}"

    def __init__(self: Any, *args: Any, operator: str | TraceOperator = operator, **kwargs: Any) -> None:
        base.__init__(self, *args, operator=_check_fixed(algo, self._fixed_operator, operator), **kwargs)

    signature = inspect.signature(base)
    fixed_signature = signature.replace(
        parameters=[p.replace(default=operator) if p.name == "operator" else p for p in signature.parameters.values()]
    )
    doc = (
        f":class:`~sb3_t4.{base.__name__}` with the operator fixed to ``{operator!r}`` "
        f"(:class:`~{operator_cls.__module__}.{operator_cls.__qualname__}`; RL Zoo: ``{algo}``)."
    )
    namespace = {"__init__": __init__, "__doc__": doc, "__module__": "sb3_t4.zoo", "_fixed_operator": operator}
    namespace["__signature__"] = fixed_signature
    cls = type(name, (base,), namespace)
    cls.__qualname__ = name
    return cls


def fixed_operator_class(backbone: str, operator: str) -> type[MultiStepMixin]:
    """The backbone's class with ``operator`` fixed (the class of the zoo algorithm ``<backbone>_<operator>``)."""
    if backbone not in BACKBONES:
        raise ValueError(f"Unknown backbone {backbone!r}: expected one of {sorted(BACKBONES)}")
    return _fixed_class(backbone, operator, operator_class(operator))


def zoo_algos() -> dict[str, ZooAlgo]:
    """RL Zoo name -> algorithm, for the operators registered now (backbone-major, operators in report order)."""
    table: dict[str, ZooAlgo] = {}
    for backbone, row in BACKBONES.items():
        table[f"{backbone}_{MAIN_OPERATOR}"] = ZooAlgo(row.load(), backbone, MAIN_OPERATOR)
        for operator in operator_order():
            if operator not in ("one_step", MAIN_OPERATOR):
                table[f"{backbone}_{operator}"] = ZooAlgo(fixed_operator_class(backbone, operator), backbone, operator)
    return table


#: RL Zoo name -> algorithm (the names ``--algo`` accepts once :func:`sb3_t4.zoo.register` has run).
ZOO_ALGOS: Mapping[str, ZooAlgo] = RegistryView(zoo_algos, "ZOO_ALGOS")


# ---------------------------------------------------------------------------------- packaged hyperparameters


def hyperparams_dir() -> Path:
    """
    The folder holding ``<algo>.yml`` for every zoo algorithm of the built-in operators.

    An installed wheel carries the files inside the package (``sb3_t4/hyperparams/``, copied there
    from the repository's ``hyperparams/`` at build time); a source checkout or an editable install
    reads the repository's ``hyperparams/`` directly (the same rule as rl_zoo3's own lookup).
    """
    package = Path(__file__).resolve().parent.parent
    packaged = package / "hyperparams"
    return packaged if packaged.is_dir() else package.parent / "hyperparams"


@functools.cache
def _derived_dir() -> Path:
    return Path(tempfile.mkdtemp(prefix="sb3_t4_hyperparams_"))


def hyperparams_path(algo: str) -> Path:
    """
    ``hyperparams/<algo>.yml``, the default configuration of a zoo algorithm. An operator registered by
    the user has no file of its own: its YAML is ``<backbone>_t4.yml`` with the operator replaced and T4's
    ``operator_kwargs`` dropped (the new operator's options take their defaults), written once to a temporary folder.
    """
    if algo not in ZOO_ALGOS:
        raise ValueError(f"Unknown sb3_t4 zoo algorithm {algo!r}: expected one of {sorted(ZOO_ALGOS)}")
    path = hyperparams_dir() / f"{algo}.yml"
    if path.is_file():
        return path
    zoo_algo = ZOO_ALGOS[algo]
    derived = _derived_dir() / f"{algo}.yml"
    if not derived.is_file():
        with open(hyperparams_dir() / f"{zoo_algo.backbone}_{MAIN_OPERATOR}.yml") as file:
            config = yaml.safe_load(file)
        for entry in config.values():
            entry["operator"] = zoo_algo.operator
            entry.pop("operator_kwargs", None)  # the options of the main operator (T4's disagreement)
        with open(derived, "w") as file:
            file.write(f"# derived from {zoo_algo.backbone}_{MAIN_OPERATOR}.yml for the operator {zoo_algo.operator!r}\n")
            yaml.safe_dump(config, file, sort_keys=False)
    return derived
