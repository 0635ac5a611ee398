"""
Name registries and the tables derived from them: a registry (:class:`Registry`) is a dict that calls back its
subscribers with the name of every entry added to it; a :class:`RegistryView` is a read-only mapping rebuilt from its
source on every access. The operators (:data:`sb3_t4.operators.OPERATORS`) are such a registry; RL Zoo's algorithms
and the benchmark presets are views of it, and the zoo glue subscribes to it.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator, Mapping
from typing import TypeVar

__all__ = ["Registry", "RegistryView"]

_V = TypeVar("_V")


class Registry(dict[str, _V]):
    """
    A ``name -> entry`` dict whose subscribers are called with each name set from then on (new or rebound).

    :param kind: what the entries are, for ``repr``
    """

    def __init__(self, kind: str) -> None:
        super().__init__()
        self.kind = kind
        self._subscribers: list[Callable[[str], None]] = []

    def subscribe(self, callback: Callable[[str], None]) -> None:
        """Call ``callback(name)`` after every later ``registry[name] = entry`` (once per callback, however often given)."""
        if callback not in self._subscribers:
            self._subscribers.append(callback)

    def unsubscribe(self, callback: Callable[[str], None]) -> None:
        """Stop calling ``callback`` (nothing happens when it is not subscribed)."""
        if callback in self._subscribers:
            self._subscribers.remove(callback)

    def __setitem__(self, name: str, entry: _V) -> None:
        super().__setitem__(name, entry)
        for callback in list(self._subscribers):
            callback(name)

    def __repr__(self) -> str:
        return f"Registry({self.kind}: {sorted(self)})"


class RegistryView(Mapping[str, _V]):
    """
    A read-only mapping rebuilt on every access (``build()`` returns the table), so that what is derived from a
    registry (RL Zoo's algorithms, the benchmark presets) follows it.
    """

    def __init__(self, build: Callable[[], dict[str, _V]], name: str) -> None:
        self._build = build
        self._name = name

    def __getitem__(self, key: str) -> _V:
        return self._build()[key]

    def __iter__(self) -> Iterator[str]:
        return iter(self._build())

    def __len__(self) -> int:
        return len(self._build())

    def __repr__(self) -> str:
        return f"{self._name}({sorted(self)})"
