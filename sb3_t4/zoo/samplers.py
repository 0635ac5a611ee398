"""Optuna samplers and ``--trial-id`` converters of sb3_t4's zoo algorithms: the zoo's own, plus the trace parameters."""

from __future__ import annotations

import functools
import os
from collections.abc import Callable
from typing import Any

from sb3_t4.operators import operator_class
from sb3_t4.zoo.algorithms import ZOO_ALGOS

__all__ = [
    "CAP_LENGTH_RANGE",
    "CHUNK_LENGTH_VARIABLE",
    "LAMBDA_RANGE",
    "chunk_length_choices",
    "convert_params",
    "named",
    "sample_params",
    "sample_trace_params",
]

#: Search space of the trace parameters: ``cap_length`` (int, inclusive bounds) and ``lambda_`` (float).
CAP_LENGTH_RANGE = (2, 10)
LAMBDA_RANGE = (0.0, 1.0)
#: The environment variable that adds ``chunk_length`` to the search space: its choices, comma-separated (``1,8``).
CHUNK_LENGTH_VARIABLE = "SB3_T4_TUNE_CHUNK_LENGTH"


def chunk_length_choices() -> list[int] | None:
    """
    The ``chunk_length`` choices that :data:`CHUNK_LENGTH_VARIABLE` sets (``None`` when it is unset or empty: the
    sampler then leaves ``chunk_length`` to the YAML). A zoo ``-optimize`` run reads it from its environment.
    """
    text = os.environ.get(CHUNK_LENGTH_VARIABLE, "").strip()
    if not text:
        return None
    try:
        choices = [int(part) for part in text.split(",")]
    except ValueError:
        choices = []
    if not choices or any(choice < 1 for choice in choices):
        raise ValueError(f"{CHUNK_LENGTH_VARIABLE} must be comma-separated integers >= 1 (e.g. 1,4,8,16), got {text!r}")
    return sorted(set(choices))


def sample_trace_params(trial: Any, operator: str, chunk_lengths: list[int] | None = None) -> dict[str, Any]:
    """
    The trace parameters of ``operator`` drawn from an Optuna trial, as the algorithm's arguments: ``cap_length``
    always, ``lambda_`` for the operators whose targets depend on it (``uses_lambda``), ``operator_kwargs`` with
    each option the operator declares choices for (``option_choices``; T4's ``disagreement``), a categorical, and
    ``chunk_length``, a categorical over ``chunk_lengths`` when given (by default :func:`chunk_length_choices`).
    """
    cls = operator_class(operator)
    params: dict[str, Any] = {"cap_length": trial.suggest_int("cap_length", *CAP_LENGTH_RANGE)}
    if cls.uses_lambda:
        params["lambda_"] = trial.suggest_float("lambda_", *LAMBDA_RANGE)
    options = {name: trial.suggest_categorical(name, list(values)) for name, values in cls.option_choices.items()}
    if options:
        params["operator_kwargs"] = options
    chunk_lengths = chunk_length_choices() if chunk_lengths is None else chunk_lengths
    if chunk_lengths:
        params["chunk_length"] = trial.suggest_categorical("chunk_length", list(chunk_lengths))
    return params


def _operator_kwargs(params: dict[str, Any], operator: str) -> dict[str, Any]:
    """A trial's stored parameters with the operator's options (stored under their own names) as ``operator_kwargs``."""
    params = dict(params)
    options = {name: params.pop(name) for name in operator_class(operator).option_choices if name in params}
    if options:
        params["operator_kwargs"] = options
    return params


def sample_params(trial: Any, n_actions: int, n_envs: int, additional_args: dict, *, algo: str) -> dict[str, Any]:
    """
    Sampler for a zoo algorithm of sb3_t4: the backbone's parameters exactly as the zoo samples them
    (``HYPERPARAMS_SAMPLER["sac"]``, ``["td3"]``, ``["dqn"]``, ``["qrdqn"]`` or ``["tqc"]``), plus
    :func:`sample_trace_params`.
    """
    from rl_zoo3.hyperparams_opt import HYPERPARAMS_SAMPLER

    zoo_algo = ZOO_ALGOS[algo]
    hyperparams = HYPERPARAMS_SAMPLER[zoo_algo.backbone](trial, n_actions, n_envs, additional_args)
    hyperparams.update(sample_trace_params(trial, zoo_algo.operator))
    return hyperparams


def convert_params(sampled_params: dict[str, Any], *, algo: str) -> dict[str, Any]:
    """
    Converter for ``--trial-id``: a trial's stored parameters to hyperparameters, by the backbone's zoo converter
    (``cap_length``, ``lambda_`` and ``chunk_length`` are stored as such and pass through; the operator's options are
    gathered into ``operator_kwargs``).
    """
    from rl_zoo3.hyperparams_opt import HYPERPARAMS_CONVERTER

    zoo_algo = ZOO_ALGOS[algo]
    return _operator_kwargs(HYPERPARAMS_CONVERTER[zoo_algo.backbone](dict(sampled_params)), zoo_algo.operator)


def named(function: Callable[..., dict[str, Any]], algo: str, kind: str) -> Callable[..., dict[str, Any]]:
    """``function`` with ``algo=algo`` bound, named ``<kind>_<algo>_params`` (the zoo prints the names)."""
    bound = functools.partial(function, algo=algo)
    functools.update_wrapper(bound, function)
    bound.__name__ = bound.__qualname__ = f"{kind}_{algo}_params"  # type: ignore[attr-defined]
    return bound
