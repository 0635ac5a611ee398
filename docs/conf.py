"""
Sphinx configuration of the sb3_t4 documentation.

Build the site with ``sphinx-build -W -b html docs docs/_build/html`` and run its examples with
``sphinx-build -W -b doctest docs docs/_build/doctest`` (``pip install -e ".[docs]"``). With ``SB3_T4_DOCS_OFFLINE=1``
the build makes no network request: the links into the Python, NumPy, PyTorch, Gymnasium and Stable-Baselines3
documentation (intersphinx) are left out, and the references they would resolve stay plain text.
"""

from __future__ import annotations

import os
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))  # document the checkout's sources, whether or not it is installed

from sb3_t4.version import __version__  # noqa: E402

project = "sb3_t4"
author = "sb3_t4 contributors"
copyright = "sb3_t4 contributors"
release = __version__
version = ".".join(__version__.split(".")[:2])

extensions = [
    "sphinx.ext.autodoc",
    "sphinx.ext.doctest",
    "sphinx.ext.mathjax",
    "sphinx.ext.viewcode",
    "myst_parser",
]
if not os.environ.get("SB3_T4_DOCS_OFFLINE"):
    extensions.append("sphinx.ext.intersphinx")
    intersphinx_mapping = {
        "python": ("https://docs.python.org/3", None),
        "numpy": ("https://numpy.org/doc/stable/", None),
        "torch": ("https://docs.pytorch.org/docs/stable/", None),
        "gymnasium": ("https://gymnasium.farama.org/", None),
        "stable_baselines3": ("https://stable-baselines3.readthedocs.io/en/master/", None),
    }

source_suffix = {".rst": "restructuredtext", ".md": "markdown"}
root_doc = "index"
exclude_patterns = ["_build"]
templates_path: list[str] = []

# Markdown (the operator contract and the changelog): $...$ math, anchors for ##/### headings
myst_enable_extensions = ["dollarmath"]
myst_heading_anchors = 3
# The rendered benchmark reports (docs/benchmarks/) link to files beside them in the repository (CSV files, the
# README of another benchmark folder) that are not pages of this site: such a link stays plain text
suppress_warnings = ["myst.xref_missing"]

# autodoc: the docstrings are reST (":param x:"), signatures keep their annotations as written
autodoc_member_order = "bysource"
autodoc_typehints = "signature"
autodoc_preserve_defaults = True
autodoc_default_options = {"show-inheritance": True}

# doctest: every example runs in a temporary working directory (models and logs are written there), on one thread
doctest_global_setup = """
import os as _os
import tempfile as _tempfile

import torch as _torch

_torch.set_num_threads(1)
_docs_cwd = _os.getcwd()
_docs_tmp = _tempfile.TemporaryDirectory()
_os.chdir(_docs_tmp.name)
"""
doctest_global_cleanup = """
_os.chdir(_docs_cwd)
_docs_tmp.cleanup()
"""
doctest_test_doctest_blocks = ""  # only the testcode/doctest directives run

html_theme = "sphinx_rtd_theme"
html_title = f"sb3_t4 {release}"
html_static_path: list[str] = []
html_show_sourcelink = False


# ---------------------------------------------------------------------------------- the backbones' table


def _backbones_table() -> list[str]:
    """The rows of ``.. backbones::``: one per row of the backbone registry, with its zoo algorithms."""
    from sb3_t4.algorithms.backbones import BACKBONES
    from sb3_t4.zoo.algorithms import zoo_algos

    algos = zoo_algos()
    updates = {"train": "updated in ``train``", "on_step": "updated in ``_on_step``", None: "none"}
    lines = [".. list-table::", "   :header-rows: 1", ""]
    lines += ["   * - class", "     - backbone", "     - actions", "     - target networks", "     - zoo ``--algo``"]
    for row in BACKBONES.values():
        owner = "sb3-contrib" if row.contrib else "SB3"
        names = ", ".join(f"``{algo}``" for algo, zoo_algo in algos.items() if zoo_algo.backbone == row.name)
        lines += [
            f"   * - :doc:`{row.class_name} <{row.name}>`",
            f"     - {owner}'s ``{row.parent.rsplit('.', 1)[1]}``",
            f"     - ``{row.action_space}``",
            f"     - {updates[row.target_update]}",
            f"     - {names}",
        ]
    return lines


def setup(app: object) -> None:
    from docutils import nodes
    from docutils.statemachine import StringList
    from sphinx.util.docutils import SphinxDirective

    class Backbones(SphinxDirective):
        """``.. backbones::``: the table of the backbones, from :data:`sb3_t4.algorithms.backbones.BACKBONES`."""

        def run(self) -> list[nodes.Node]:
            container = nodes.container()
            self.state.nested_parse(StringList(_backbones_table(), source="backbones"), self.content_offset, container)
            return list(container.children)

    app.add_directive("backbones", Backbones)  # type: ignore[attr-defined]
