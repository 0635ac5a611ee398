"""
Build step of sb3_t4 for what RL Zoo needs beside the Python code (``setup.cfg``: ``cmdclass``; not installed).

``build_py`` is setuptools' own, plus two kinds of files:

- ``hyperparams/*.yml`` (the repository's, the only copy in the source tree) are copied to
  ``<build_lib>/sb3_t4/hyperparams/``, so a wheel carries them inside the package, where
  ``sb3_t4.zoo.hyperparams_dir()`` looks first;
- ``sb3_t4_zoo_hook.pth`` is copied to ``<build_lib>/``, the root of the wheel, which an installer
  puts in site-packages: the interpreter then runs its one line at start-up (the import hook).

Editable installs (PEP 660): the YAML stay in the checkout (``hyperparams_dir()`` falls back to
``<checkout>/hyperparams``; in ``editable_mode=strict`` they are linked through
:meth:`build_py.get_output_mapping`), and the ``.pth`` is written into the root of the editable
wheel that setuptools is assembling, where it also puts the distribution's data files.

Every extra file is listed by :meth:`build_py.get_source_files`, so an sdist carries them too.
"""

from __future__ import annotations

import os
import warnings
from glob import glob

from setuptools.command.build_py import build_py as _build_py

PACKAGE = "sb3_t4"
HOOK_PTH = "sb3_t4_zoo_hook.pth"
HYPERPARAMS = "hyperparams"


class build_py(_build_py):
    """setuptools' ``build_py``, plus the packaged RL Zoo YAML and the import hook's ``.pth`` (module docstring)."""

    def _extra_sources(self) -> list[str]:
        return [HOOK_PTH, *sorted(glob(os.path.join(HYPERPARAMS, "*.yml")))]

    def _extra_mapping(self) -> dict[str, str]:
        """``{destination under build_lib: source relative to the project root}`` of the extra files."""
        mapping = {os.path.join(self.build_lib, HOOK_PTH): HOOK_PTH}
        for source in sorted(glob(os.path.join(HYPERPARAMS, "*.yml"))):
            mapping[os.path.join(self.build_lib, PACKAGE, HYPERPARAMS, os.path.basename(source))] = source
        return mapping

    def run(self) -> None:
        super().run()
        if self.editable_mode:
            self._add_pth_to_editable_wheel()
            return
        for target, source in self._extra_mapping().items():
            self.mkpath(os.path.dirname(target))
            self.copy_file(source, target, preserve_mode=False)

    def _add_pth_to_editable_wheel(self) -> None:
        # setuptools' editable_wheel points install_lib at the unpacked editable wheel (a temporary
        # folder named "<name>-<version>-0.editable-<tag>.whl"); what lies there goes to site-packages
        root = getattr(self.get_finalized_command("install"), "install_lib", None)
        if not root or not str(root).rstrip(os.sep).endswith(".whl") or not os.path.isdir(root):
            warnings.warn(
                f"sb3_t4: cannot locate the editable wheel being built (install_lib={root!r}); the RL Zoo import "
                "hook is not installed: use zoo_scripts/train.py or call sb3_t4.zoo.register()",
                stacklevel=1,
            )
            return
        self.copy_file(HOOK_PTH, os.path.join(root, HOOK_PTH), preserve_mode=False)

    def get_output_mapping(self) -> dict[str, str]:
        return dict(sorted({**super().get_output_mapping(), **self._extra_mapping()}.items()))

    def get_outputs(self, include_bytecode: bool = True) -> list[str]:  # type: ignore[override]
        outputs = list(super().get_outputs(include_bytecode))
        return outputs + [target for target in self._extra_mapping() if target not in outputs]

    def get_source_files(self) -> list[str]:
        return [*super().get_source_files(), *self._extra_sources(), os.path.basename(__file__)]
