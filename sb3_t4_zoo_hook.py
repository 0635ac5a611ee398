"""
Import hook registering sb3_t4's algorithms in RL Zoo when, and only when, ``rl_zoo3`` is imported.

RL Zoo has no plugin mechanism, so ``sb3_t4_zoo_hook.pth`` (installed into site-packages with
sb3_t4) runs ``sb3_t4_zoo_hook.install()`` at interpreter start-up. That puts a finder at the head
of ``sys.meta_path`` that ignores every module except ``rl_zoo3``; on the first import of
``rl_zoo3`` it lets the other finders locate the package as usual, wraps its loader, and right
after ``rl_zoo3/__init__.py`` has run it removes itself and calls ``sb3_t4.zoo.register()``.

- lazy: this module imports nothing beyond ``os`` and ``sys`` (already loaded at start-up); a
  process that never imports ``rl_zoo3`` never imports sb3_t4, torch, rl_zoo3 or optuna;
- idempotent: :func:`install` adds at most one finder, and ``register()`` may run any number of times;
- switchable off: ``SB3_T4_NO_ZOO_HOOK=1`` (any value but empty, ``0``, ``false``, ``no``) in the
  environment of the process at start-up; then use ``zoo_scripts/train.py`` or call
  ``sb3_t4.zoo.register()`` yourself.

A failure inside ``register()`` is reported as a warning and never breaks the import of ``rl_zoo3``.
"""

import os
import sys

TYPE_CHECKING = False  # (not typing.TYPE_CHECKING: the hook imports nothing at start-up)
if TYPE_CHECKING:
    from importlib.abc import Loader
    from importlib.machinery import ModuleSpec
    from types import ModuleType

ENV_VAR = "SB3_T4_NO_ZOO_HOOK"
TARGET = "rl_zoo3"


def disabled() -> bool:
    """Whether ``SB3_T4_NO_ZOO_HOOK`` switches the hook off."""
    return os.environ.get(ENV_VAR, "").strip().lower() not in ("", "0", "false", "no")


def _register() -> None:
    try:
        import sb3_t4.zoo

        sb3_t4.zoo.register()
    except Exception as error:
        import warnings

        warnings.warn(
            f"sb3_t4 could not register its algorithms in RL Zoo: {error!r}. Run zoo_scripts/train.py or call "
            f"sb3_t4.zoo.register() instead; set {ENV_VAR}=1 to switch the import hook off.",
            RuntimeWarning,
            stacklevel=2,
        )


class _RegisteringLoader:
    """Runs the real loader of ``rl_zoo3``, puts it back on the module, then registers sb3_t4."""

    def __init__(self, loader: "Loader") -> None:
        self.loader = loader

    def create_module(self, spec: "ModuleSpec") -> "ModuleType | None":
        create = getattr(self.loader, "create_module", None)
        return None if create is None else create(spec)

    def exec_module(self, module: "ModuleType") -> None:
        self.loader.exec_module(module)
        module.__loader__ = self.loader
        if getattr(module, "__spec__", None) is not None:
            module.__spec__.loader = self.loader
        uninstall()
        _register()

    def __getattr__(self, name: str) -> object:
        return getattr(self.loader, name)


class ZooFinder:
    """``sys.meta_path`` finder that only answers for ``rl_zoo3`` (see the module docstring)."""

    sb3_t4_zoo_hook = True  # recognised by install() and uninstall(), even across reloads of this module

    def __init__(self) -> None:
        self._searching = False

    def find_spec(self, fullname: str, path: object = None, target: object = None) -> "ModuleSpec | None":
        if fullname != TARGET or self._searching:
            return None
        self._searching = True
        try:
            for finder in sys.meta_path:
                find_spec = getattr(finder, "find_spec", None)
                if finder is self or find_spec is None:
                    continue
                spec = find_spec(fullname, path, target)
                if spec is not None:
                    break
            else:
                return None
        finally:
            self._searching = False
        if spec.loader is None or not hasattr(spec.loader, "exec_module"):
            return None
        spec.loader = _RegisteringLoader(spec.loader)
        return spec


def _is_hook(finder: object) -> bool:
    return getattr(finder, "sb3_t4_zoo_hook", False) is True


def install() -> bool:
    """
    Install the finder (once). If ``rl_zoo3`` is already imported, register right away instead.

    :return: whether the hook is active (False when switched off by ``SB3_T4_NO_ZOO_HOOK``)
    """
    if disabled():
        return False
    if TARGET in sys.modules:
        _register()
    elif not any(_is_hook(finder) for finder in sys.meta_path):
        sys.meta_path.insert(0, ZooFinder())
    return True


def uninstall() -> None:
    """Remove the finder from ``sys.meta_path`` (registrations already made stay)."""
    sys.meta_path[:] = [finder for finder in sys.meta_path if not _is_hook(finder)]
