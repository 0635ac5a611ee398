"""
Every ``python -m sb3_t4.experiments`` command that the repository's prose shows parses with the package's own parser.

The README, the docs pages, the benchmark reports, READMEs and scripts, and the package's docstrings show commands
that users paste. A renamed or mistyped option (``run --workers`` for ``run --n-jobs``) would only show when someone
ran it; here each command is parsed, not run. Commands are read from the text with shell continuations joined, up to
the first shell operator (a redirection, ``&``, a pipe) or comment. A command is checked when it passes an option
(``--x``) and is not output (``run: error: ...``) or a template: one with an upper-case placeholder (``--steps N``,
``COMMIT``) stands for many commands and is left out.
"""

from __future__ import annotations

import contextlib
import io
import re
import shlex
from pathlib import Path

import pytest

from sb3_t4.experiments.__main__ import SUBCOMMANDS, build_parser

ROOT = Path(__file__).resolve().parents[1]
PREFIX = "python -m sb3_t4.experiments "
PLACEHOLDER = re.compile(r"^[A-Z][A-Z0-9_]*$|\.\.\.|<[^>]+>")
SHELL_OPERATORS = {"&", "|", ";", "&&", "||", ")", "<"}


def documented_files() -> list[Path]:
    patterns = ["README.md", "docs/**/*.md", "docs/**/*.rst", "benchmarks/**/*.md", "benchmarks/**/*.sh"]
    patterns += ["benchmarks/**/*.py", "sb3_t4/**/*.py"]
    files = {path for pattern in patterns for path in ROOT.glob(pattern)}
    return sorted(path for path in files if "_build" not in path.parts)


def commands(text: str) -> list[tuple[int, list[str]]]:
    """``(line, argv)`` of every command of ``text`` that this file checks (see the module's docstring)."""
    found = []
    lines = text.split("\n")
    for number, line in enumerate(lines, 1):
        at = line.find(PREFIX)
        if at < 0:
            continue
        command = line[at + len(PREFIX) :]
        follow = number
        span = "``" if line[:at].endswith("``") else "`" if line[:at].endswith("`") else None
        if span:  # an inline code span, which prose may wrap over lines
            while span not in command and follow < len(lines):
                command += " " + lines[follow].strip()
                follow += 1
            command = command.split(span)[0]
        while command.rstrip().endswith("\\") and follow < len(lines):  # a shell continuation
            command = command.rstrip()[:-1] + " " + lines[follow].strip()
            follow += 1
        try:
            words = shlex.split(command, comments=True)
        except ValueError:  # a quote that a sentence opened: prose, not a command
            continue
        argv = []
        for word in words:
            if word in SHELL_OPERATORS or word.startswith((">", "2>", "&>")):
                break
            argv.append(word)
        if not argv or argv[0] not in SUBCOMMANDS:  # output (``run: error: ...``) or prose
            continue
        if not any(word.startswith("--") for word in argv) or any(PLACEHOLDER.search(word) for word in argv):
            continue
        found.append((number, argv))
    return found


def parse_error(argv: list[str]) -> str | None:
    """What the parser says of ``argv``, or None when it parses."""
    said = io.StringIO()
    try:
        with contextlib.redirect_stderr(said), contextlib.redirect_stdout(io.StringIO()):
            build_parser().parse_args(argv)
    except SystemExit as exit:
        if exit.code:
            return said.getvalue().strip().splitlines()[-1]
    return None


def test_every_documented_command_parses():
    checked, wrong = 0, []
    for path in documented_files():
        for number, argv in commands(path.read_text()):
            checked += 1
            error = parse_error(argv)
            if error is not None:
                wrong.append(f"{path.relative_to(ROOT)}:{number}: {shlex.join(argv)}\n    {error}")
    assert not wrong, "\n".join(wrong)
    assert checked >= 40, f"only {checked} documented commands found: has the prefix or the layout changed?"


@pytest.mark.parametrize(
    "text, expected",
    [
        (
            "    python -m sb3_t4.experiments run --preset walker --n-jobs 2 >> run.log 2>&1 &",
            ["run", "--preset", "walker", "--n-jobs", "2"],
        ),
        (
            "nohup python -m sb3_t4.experiments run --preset walker \\\n    --log-dir /x --n-jobs 2 &",
            ["run", "--preset", "walker", "--log-dir", "/x", "--n-jobs", "2"],
        ),
        (
            "Then `python -m sb3_t4.experiments analyze --log-dir a b --out c` writes",
            ["analyze", "--log-dir", "a", "b", "--out", "c"],
        ),
        ("python -m sb3_t4.experiments list --preset walker   # the price", ["list", "--preset", "walker"]),
        ("python -m sb3_t4.experiments run --preset hopper --steps N", None),
        ("python -m sb3_t4.experiments run: error: logs is in use by another driver", None),
        ("`python -m sb3_t4.experiments pack` writes the runs", None),
        (
            "run: `python -m sb3_t4.experiments run --preset x\n--n-jobs 2` (resumable)",
            ["run", "--preset", "x", "--n-jobs", "2"],
        ),
        (
            "(``python -m sb3_t4.experiments run --preset\n  hopper --n-jobs 2``, then",
            ["run", "--preset", "hopper", "--n-jobs", "2"],
        ),
    ],
)
def test_the_commands_read_from_text(text, expected):
    found = commands(text)
    assert (found[0][1] if found else None) == expected


def test_a_wrong_option_is_reported():
    assert "unrecognized arguments: --workers 2" in parse_error(["run", "--preset", "walker", "--workers", "2"])
    assert parse_error(["run", "--preset", "walker", "--n-jobs", "2"]) is None
