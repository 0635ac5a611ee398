"""
The documentation: ``docs/`` builds with Sphinx with warnings as errors and without network (no intersphinx), the
examples of its pages run (Sphinx's doctest builder for the reST pages, a subprocess for the Python blocks of the
Markdown contract), and the README keeps its set-up commands and points at pages that exist.

Needs the ``docs`` extra (Sphinx, the Read the Docs theme, myst-parser), which ``tests`` includes.
"""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import pytest
from conftest import zoo_env

from sb3_t4.algorithms.backbones import BACKBONES

pytest.importorskip("sphinx")
pytest.importorskip("myst_parser")
pytest.importorskip("sphinx_rtd_theme")

REPO = Path(__file__).resolve().parents[1]
DOCS = REPO / "docs"
TIMEOUT = 300


def sphinx(builder: str, out: Path, doctrees: Path) -> subprocess.CompletedProcess:
    command = [sys.executable, "-m", "sphinx", "-W", "--keep-going", "-q", "-b", builder, "-d", str(doctrees)]
    env = zoo_env(SB3_T4_DOCS_OFFLINE="1", PYTHONPATH=str(REPO))
    return subprocess.run(
        [*command, str(DOCS), str(out)], cwd=out.parent, env=env, capture_output=True, text=True, timeout=TIMEOUT
    )


def python_blocks(markdown: str) -> list[str]:
    return re.findall(r"^```python\n(.*?)^```", markdown, flags=re.DOTALL | re.MULTILINE)


def test_docs_build_without_warnings_and_their_examples_run(tmp_path):
    doctrees = tmp_path / "doctrees"
    html = sphinx("html", tmp_path / "html", doctrees)
    assert html.returncode == 0, html.stdout[-3000:] + html.stderr[-5000:]
    pages = {path.relative_to(tmp_path / "html").as_posix() for path in (tmp_path / "html").rglob("*.html")}
    for page in ("index.html", "operators.html", "changelog.html", "results.html", "api/operators.html"):
        assert page in pages, page
    index = (tmp_path / "html" / "algorithms" / "index.html").read_text()
    for row in BACKBONES.values():  # a page per backbone of the registry, each in the generated table
        assert f"algorithms/{row.name}.html" in pages, row.name
        assert f'href="{row.name}.html"' in index and f"{row.name}_retrace" in index, row.name
    for operator in ("one_step", "nstep", "pql", "retrace", "t4"):
        assert f"operators/{operator}.html" in pages
    contract = (tmp_path / "html" / "operators.html").read_text()
    assert "Trace operators: the contract" in contract and "<table" in contract  # the Markdown rendered, tables too
    assert "SACMultiStep" in (tmp_path / "html" / "algorithms" / "sac.html").read_text()  # autodoc ran
    assert "0.2.0" in (tmp_path / "html" / "changelog.html").read_text()

    doctest = sphinx("doctest", tmp_path / "doctest", doctrees)
    summary = (tmp_path / "doctest" / "output.txt").read_text() if (tmp_path / "doctest" / "output.txt").exists() else ""
    assert doctest.returncode == 0, summary[-6000:] + doctest.stderr[-3000:]
    totals = summary.rsplit("Doctest summary", 1)[-1]
    tests = int(re.search(r"^\s*(\d+) tests$", totals, flags=re.MULTILINE).group(1))
    assert tests >= 25 and "0 failures in tests" in totals, totals


def test_the_contracts_python_examples_run(tmp_path):
    blocks = python_blocks((DOCS / "operators.md").read_text())
    assert len(blocks) == 3
    script = tmp_path / "contract_examples.py"
    script.write_text("\n".join(blocks))
    result = subprocess.run(
        [sys.executable, str(script)],
        cwd=tmp_path,
        env=zoo_env(PYTHONPATH=str(REPO)),
        capture_output=True,
        text=True,
        timeout=TIMEOUT,
    )
    assert result.returncode == 0, result.stderr[-3000:]


def test_readme_keeps_its_setup_commands_and_is_short():
    readme = (REPO / "README.md").read_text()
    assert len(readme.splitlines()) < 300
    first_block = readme.split("```bash\n", 1)[1].split("```", 1)[0]
    commands = [line for line in first_block.splitlines() if line and not line.startswith("#")]
    assert commands == [
        'pip install torch==2.13.0 && pip install ".[extra]" && python -m sb3_t4 --env Pendulum-v1 --steps 10000',
        'pip install torch==2.13.0 && pip install -e ".[tests]" && python -m pytest -m "not slow"',
    ]
    ci = (REPO / ".ci" / "run").read_text()  # the second command is what CI runs
    assert "pip install torch==2.13.0" in ci and 'pip install -e ".[tests]"' in ci and 'python -m pytest -m "not slow"' in ci
    install = (DOCS / "guide" / "install.rst").read_text()
    assert all(command in install for command in commands)


def test_readme_links_to_pages_that_exist():
    readme = (REPO / "README.md").read_text()
    links = re.findall(r"\]\(((?:docs|benchmarks)/[^)#]*)\)", readme)
    assert len(links) >= 15
    for link in links:
        assert (REPO / link).exists(), link


def test_every_committed_report_is_rendered():
    reports = {path.read_text().split("\n", 1)[0] for path in (DOCS / "benchmarks").glob("*.md")}
    for report in (
        "quick/report.md",
        "hopper/report.md",
        "sparse/report.md",
        "sparse/catch/report.md",
        "sparse/catch40k/report.md",
        "tabular/summary.md",
        "tabular/theorem1.md",
        "walker/README.md",
        "hopper-chunks/report.md",
    ):
        assert f"```{{include}} ../../benchmarks/{report}" in reports, report
