"""
RL Zoo glue: sb3_t4's algorithms as first-class `rl_zoo3 <https://github.com/DLR-RM/rl-baselines3-zoo>`_ algorithms.

:func:`register` adds to RL Zoo, in place (the zoo's scripts read these objects when they run):

- ``rl_zoo3.utils.ALGOS``: ``sac_t4`` and ``td3_t4`` (:class:`~sb3_t4.SACMultiStep` and
  :class:`~sb3_t4.TD3MultiStep`, whose ``operator`` stays settable) and the baselines with a fixed
  operator ``sac_nstep``, ``sac_pql``, ``sac_retrace``, ``td3_nstep``, ``td3_pql``, ``td3_retrace``
  (one-step is the zoo's own ``sac``/``td3``); for discrete actions ``dqn_t4`` and ``qrdqn_t4``
  (:class:`~sb3_t4.DQNMultiStep` and :class:`~sb3_t4.QRDQNMultiStep`) and ``dqn_nstep``, ``dqn_pql``,
  ``dqn_retrace``, ``qrdqn_nstep``, ``qrdqn_pql``, ``qrdqn_retrace`` (one-step is ``dqn``/``qrdqn``);
- ``rl_zoo3.hyperparams_opt.HYPERPARAMS_SAMPLER``: the zoo's SAC/TD3/DQN/QR-DQN sampler, unchanged,
  plus ``cap_length``, ``lambda_`` (operators with traces) and ``disagreement`` (T4);
- ``rl_zoo3.hyperparams_opt.HYPERPARAMS_CONVERTER``: the zoo's off-policy converter, so that
  ``--trial-id`` re-runs a trial (the trace parameters are stored under their own names);
- ``rl_zoo3.exp_manager.ExperimentManager``: without ``-conf``, these algorithms read the YAML
  shipped with sb3_t4 (``hyperparams/<algo>.yml``) instead of ``rl_zoo3/hyperparams/<algo>.yml``;
  and ``noise_type: null`` (a TD3 trial without action noise) means "no noise" instead of being
  passed on to the constructor.

:func:`register` is idempotent. It runs by itself when ``rl_zoo3`` is imported (the import hook
``sb3_t4_zoo_hook``, installed with the package; ``SB3_T4_NO_ZOO_HOOK=1`` switches it off); the
explicit route is ``zoo_scripts/train.py`` / ``zoo_scripts/enjoy.py`` or calling it before the zoo's
``train()``. This module imports neither rl_zoo3 nor optuna until :func:`register` is called.
"""

from __future__ import annotations

import functools
import inspect
from collections.abc import Callable
from pathlib import Path
from typing import Any, NamedTuple

from sb3_t4.common import operator_class
from sb3_t4.dqn_multistep import DQNMultiStep
from sb3_t4.operators import DISAGREEMENTS, OPERATORS, TraceOperator
from sb3_t4.qrdqn_multistep import QRDQNMultiStep  # sb3-contrib: a dependency of rl-zoo3
from sb3_t4.sac_multistep import SACMultiStep
from sb3_t4.td3_multistep import TD3MultiStep

__all__ = [
    "ZOO_ALGOS",
    "DQNNStep",
    "DQNPengQLambda",
    "DQNRetrace",
    "QRDQNNStep",
    "QRDQNPengQLambda",
    "QRDQNRetrace",
    "SACNStep",
    "SACPengQLambda",
    "SACRetrace",
    "TD3NStep",
    "TD3PengQLambda",
    "TD3Retrace",
    "ZooAlgo",
    "convert_params",
    "hyperparams_dir",
    "hyperparams_path",
    "register",
    "sample_params",
    "sample_trace_params",
]

# ---------------------------------------------------------------------------------- fixed-operator baselines


def _fixed(algo: str, fixed: str, operator: str | TraceOperator) -> str | TraceOperator:
    if operator_class(operator) is not OPERATORS[fixed]:
        raise ValueError(
            f"{algo} fixes operator={fixed!r}, got {operator!r}; for another operator use "
            f"{algo.split('_')[0]}_t4 with operator=... (in RL Zoo: -params operator:\"'name'\")"
        )
    return operator


class SACNStep(SACMultiStep):
    """:class:`~sb3_t4.SACMultiStep` with the uncorrected n-step operator (``operator="nstep"``; RL Zoo: ``sac_nstep``)."""

    def __init__(self, *args: Any, operator: str | TraceOperator = "nstep", **kwargs: Any):
        super().__init__(*args, operator=_fixed("sac_nstep", "nstep", operator), **kwargs)


class SACPengQLambda(SACMultiStep):
    """:class:`~sb3_t4.SACMultiStep` with Peng's Q(lambda) (``operator="pql"``; RL Zoo: ``sac_pql``)."""

    def __init__(self, *args: Any, operator: str | TraceOperator = "pql", **kwargs: Any):
        super().__init__(*args, operator=_fixed("sac_pql", "pql", operator), **kwargs)


class SACRetrace(SACMultiStep):
    """:class:`~sb3_t4.SACMultiStep` with Retrace (``operator="retrace"``; RL Zoo: ``sac_retrace``)."""

    def __init__(self, *args: Any, operator: str | TraceOperator = "retrace", **kwargs: Any):
        super().__init__(*args, operator=_fixed("sac_retrace", "retrace", operator), **kwargs)


class TD3NStep(TD3MultiStep):
    """:class:`~sb3_t4.TD3MultiStep` with the uncorrected n-step operator (``operator="nstep"``; RL Zoo: ``td3_nstep``)."""

    def __init__(self, *args: Any, operator: str | TraceOperator = "nstep", **kwargs: Any):
        super().__init__(*args, operator=_fixed("td3_nstep", "nstep", operator), **kwargs)


class TD3PengQLambda(TD3MultiStep):
    """:class:`~sb3_t4.TD3MultiStep` with Peng's Q(lambda) (``operator="pql"``; RL Zoo: ``td3_pql``)."""

    def __init__(self, *args: Any, operator: str | TraceOperator = "pql", **kwargs: Any):
        super().__init__(*args, operator=_fixed("td3_pql", "pql", operator), **kwargs)


class TD3Retrace(TD3MultiStep):
    """:class:`~sb3_t4.TD3MultiStep` with Retrace (``operator="retrace"``; RL Zoo: ``td3_retrace``)."""

    def __init__(self, *args: Any, operator: str | TraceOperator = "retrace", **kwargs: Any):
        super().__init__(*args, operator=_fixed("td3_retrace", "retrace", operator), **kwargs)


class DQNNStep(DQNMultiStep):
    """:class:`~sb3_t4.DQNMultiStep` with the uncorrected n-step operator (``operator="nstep"``; RL Zoo: ``dqn_nstep``)."""

    def __init__(self, *args: Any, operator: str | TraceOperator = "nstep", **kwargs: Any):
        super().__init__(*args, operator=_fixed("dqn_nstep", "nstep", operator), **kwargs)


class DQNPengQLambda(DQNMultiStep):
    """:class:`~sb3_t4.DQNMultiStep` with Peng's Q(lambda) (``operator="pql"``; RL Zoo: ``dqn_pql``)."""

    def __init__(self, *args: Any, operator: str | TraceOperator = "pql", **kwargs: Any):
        super().__init__(*args, operator=_fixed("dqn_pql", "pql", operator), **kwargs)


class DQNRetrace(DQNMultiStep):
    """:class:`~sb3_t4.DQNMultiStep` with Retrace (``operator="retrace"``; RL Zoo: ``dqn_retrace``)."""

    def __init__(self, *args: Any, operator: str | TraceOperator = "retrace", **kwargs: Any):
        super().__init__(*args, operator=_fixed("dqn_retrace", "retrace", operator), **kwargs)


class QRDQNNStep(QRDQNMultiStep):
    """:class:`~sb3_t4.QRDQNMultiStep` with the uncorrected n-step operator (``operator="nstep"``; RL Zoo: ``qrdqn_nstep``)."""

    def __init__(self, *args: Any, operator: str | TraceOperator = "nstep", **kwargs: Any):
        super().__init__(*args, operator=_fixed("qrdqn_nstep", "nstep", operator), **kwargs)


class QRDQNPengQLambda(QRDQNMultiStep):
    """:class:`~sb3_t4.QRDQNMultiStep` with Peng's Q(lambda) (``operator="pql"``; RL Zoo: ``qrdqn_pql``)."""

    def __init__(self, *args: Any, operator: str | TraceOperator = "pql", **kwargs: Any):
        super().__init__(*args, operator=_fixed("qrdqn_pql", "pql", operator), **kwargs)


class QRDQNRetrace(QRDQNMultiStep):
    """:class:`~sb3_t4.QRDQNMultiStep` with Retrace (``operator="retrace"``; RL Zoo: ``qrdqn_retrace``)."""

    def __init__(self, *args: Any, operator: str | TraceOperator = "retrace", **kwargs: Any):
        super().__init__(*args, operator=_fixed("qrdqn_retrace", "retrace", operator), **kwargs)


class ZooAlgo(NamedTuple):
    """One RL Zoo algorithm: its class, the zoo backbone whose sampler/converter it extends, its default operator."""

    cls: type[SACMultiStep] | type[TD3MultiStep] | type[DQNMultiStep] | type[QRDQNMultiStep]
    backbone: str
    operator: str


#: RL Zoo name -> algorithm (the names ``--algo`` accepts once :func:`register` has run).
ZOO_ALGOS: dict[str, ZooAlgo] = {
    "sac_t4": ZooAlgo(SACMultiStep, "sac", "t4"),
    "sac_nstep": ZooAlgo(SACNStep, "sac", "nstep"),
    "sac_pql": ZooAlgo(SACPengQLambda, "sac", "pql"),
    "sac_retrace": ZooAlgo(SACRetrace, "sac", "retrace"),
    "td3_t4": ZooAlgo(TD3MultiStep, "td3", "t4"),
    "td3_nstep": ZooAlgo(TD3NStep, "td3", "nstep"),
    "td3_pql": ZooAlgo(TD3PengQLambda, "td3", "pql"),
    "td3_retrace": ZooAlgo(TD3Retrace, "td3", "retrace"),
    "dqn_t4": ZooAlgo(DQNMultiStep, "dqn", "t4"),
    "dqn_nstep": ZooAlgo(DQNNStep, "dqn", "nstep"),
    "dqn_pql": ZooAlgo(DQNPengQLambda, "dqn", "pql"),
    "dqn_retrace": ZooAlgo(DQNRetrace, "dqn", "retrace"),
    "qrdqn_t4": ZooAlgo(QRDQNMultiStep, "qrdqn", "t4"),
    "qrdqn_nstep": ZooAlgo(QRDQNNStep, "qrdqn", "nstep"),
    "qrdqn_pql": ZooAlgo(QRDQNPengQLambda, "qrdqn", "pql"),
    "qrdqn_retrace": ZooAlgo(QRDQNRetrace, "qrdqn", "retrace"),
}

# ---------------------------------------------------------------------------------- packaged hyperparameters


def hyperparams_dir() -> Path:
    """
    The folder holding ``<algo>.yml`` for every zoo algorithm.

    An installed wheel carries the files inside the package (``sb3_t4/hyperparams/``, copied there
    from the repository's ``hyperparams/`` at build time); a source checkout or an editable install
    reads the repository's ``hyperparams/`` directly (the same rule as rl_zoo3's own lookup).
    """
    package = Path(__file__).resolve().parent
    packaged = package / "hyperparams"
    return packaged if packaged.is_dir() else package.parent / "hyperparams"


def hyperparams_path(algo: str) -> Path:
    """``hyperparams/<algo>.yml``, the default configuration of a zoo algorithm."""
    if algo not in ZOO_ALGOS:
        raise ValueError(f"Unknown sb3_t4 zoo algorithm {algo!r}: expected one of {sorted(ZOO_ALGOS)}")
    return hyperparams_dir() / f"{algo}.yml"


# ---------------------------------------------------------------------------------- Optuna

#: Search space of the trace parameters: ``cap_length`` (int, inclusive bounds) and ``lambda_`` (float).
CAP_LENGTH_RANGE = (2, 10)
LAMBDA_RANGE = (0.0, 1.0)


def sample_trace_params(trial: Any, operator: str) -> dict[str, Any]:
    """
    The trace parameters of ``operator`` drawn from an Optuna trial, under their constructor names
    (so the zoo's converter passes them through unchanged): ``cap_length`` always, ``lambda_`` for
    the operators with traces (pql, retrace, t4), ``disagreement`` for T4.
    """
    params: dict[str, Any] = {"cap_length": trial.suggest_int("cap_length", *CAP_LENGTH_RANGE)}
    if operator in ("pql", "retrace", "t4"):
        params["lambda_"] = trial.suggest_float("lambda_", *LAMBDA_RANGE)
    if operator == "t4":
        params["disagreement"] = trial.suggest_categorical("disagreement", list(DISAGREEMENTS))
    return params


def sample_params(trial: Any, n_actions: int, n_envs: int, additional_args: dict, *, algo: str) -> dict[str, Any]:
    """
    Sampler for a zoo algorithm of sb3_t4: the backbone's parameters exactly as the zoo samples them
    (``HYPERPARAMS_SAMPLER["sac"]``, ``["td3"]``, ``["dqn"]`` or ``["qrdqn"]``), plus :func:`sample_trace_params`.
    """
    from rl_zoo3.hyperparams_opt import HYPERPARAMS_SAMPLER

    zoo_algo = ZOO_ALGOS[algo]
    hyperparams = HYPERPARAMS_SAMPLER[zoo_algo.backbone](trial, n_actions, n_envs, additional_args)
    hyperparams.update(sample_trace_params(trial, zoo_algo.operator))
    return hyperparams


def convert_params(sampled_params: dict[str, Any], *, algo: str) -> dict[str, Any]:
    """
    Converter for ``--trial-id``: a trial's stored parameters to hyperparameters, by the backbone's
    zoo converter (``cap_length``, ``lambda_`` and ``disagreement`` are stored as such and pass through).
    """
    from rl_zoo3.hyperparams_opt import HYPERPARAMS_CONVERTER

    return HYPERPARAMS_CONVERTER[ZOO_ALGOS[algo].backbone](dict(sampled_params))


def _named(function: Callable[..., dict[str, Any]], algo: str, kind: str) -> Callable[..., dict[str, Any]]:
    bound = functools.partial(function, algo=algo)
    functools.update_wrapper(bound, function)
    bound.__name__ = bound.__qualname__ = f"{kind}_{algo}_params"  # type: ignore[attr-defined]
    return bound


# ---------------------------------------------------------------------------------- registration

_PATCHED = "_sb3_t4_zoo_patch"


def _patch_experiment_manager(manager: type) -> None:
    """Default YAML lookup and ``noise_type: null`` for sb3_t4's algorithms (each patch applied once)."""
    init = manager.__init__  # type: ignore[misc]
    if not getattr(init, _PATCHED, False):
        signature = inspect.signature(init)

        @functools.wraps(init)
        def __init__(self: Any, *args: Any, **kwargs: Any) -> None:
            bound = signature.bind(self, *args, **kwargs)
            algo = bound.arguments.get("algo")
            if algo in ZOO_ALGOS and bound.arguments.get("config") is None:  # an explicit -conf wins
                bound.arguments["config"] = str(hyperparams_path(algo))
            init(*bound.args, **bound.kwargs)

        setattr(__init__, _PATCHED, True)
        manager.__init__ = __init__  # type: ignore[misc]

    preprocess = manager._preprocess_action_noise  # type: ignore[attr-defined]
    if not getattr(preprocess, _PATCHED, False):

        @functools.wraps(preprocess)
        def _preprocess_action_noise(self: Any, hyperparams: dict[str, Any], *args: Any, **kwargs: Any) -> dict[str, Any]:
            if self.algo in ZOO_ALGOS and "noise_type" in hyperparams and hyperparams["noise_type"] is None:
                # The zoo's TD3 sampler draws noise_type None (no noise); --trial-id stores it as such
                hyperparams = {key: value for key, value in hyperparams.items() if key not in ("noise_type", "noise_std")}
                hyperparams["action_noise"] = None
            return preprocess(self, hyperparams, *args, **kwargs)

        setattr(_preprocess_action_noise, _PATCHED, True)
        manager._preprocess_action_noise = _preprocess_action_noise  # type: ignore[attr-defined]


def register() -> None:
    """
    Register sb3_t4's algorithms, samplers, converters and packaged YAML in RL Zoo (idempotent).

    Imports ``rl_zoo3`` (``pip install "sb3_t4[zoo]"``). Called by the import hook right after
    ``rl_zoo3`` is imported; call it yourself when the hook is off (``SB3_T4_NO_ZOO_HOOK=1``) or
    Python runs without ``site`` (``-S``).
    """
    try:
        from rl_zoo3 import exp_manager, hyperparams_opt, utils
    except ImportError as error:
        raise ImportError(f"sb3_t4.zoo needs RL Zoo: pip install 'sb3_t4[zoo]' ({error})") from error

    for algo, zoo_algo in ZOO_ALGOS.items():
        utils.ALGOS[algo] = zoo_algo.cls
        hyperparams_opt.HYPERPARAMS_SAMPLER[algo] = _named(sample_params, algo, "sample")
        hyperparams_opt.HYPERPARAMS_CONVERTER[algo] = _named(convert_params, algo, "convert")
    _patch_experiment_manager(exp_manager.ExperimentManager)
