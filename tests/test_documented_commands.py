"""
Every command line of the package that the repository's prose shows parses with the package's own parser:
``python -m sb3_t4``, ``python -m sb3_t4.experiments``, ``python -m sb3_t4.tabular`` and
``python -m sb3_t4.tabular.theorem1_report``; no prose names another ``python -m sb3_t4...`` module, and every
``python -m rl_zoo3.train`` (or ``enjoy``) names an algorithm RL Zoo knows once sb3_t4 registered its own.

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
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path

import pytest

import sb3_t4.__main__
import sb3_t4.experiments.__main__
import sb3_t4.tabular.__main__
import sb3_t4.tabular.theorem1_report

ROOT = Path(__file__).resolve().parents[1]
#: Each command line of the package: what parses its arguments (exits 2 on bad ones).
PARSERS: dict[str, Callable[[list[str]], object]] = {
    "sb3_t4": lambda argv: sb3_t4.__main__.build_parser().parse_args(argv),
    "sb3_t4.experiments": lambda argv: sb3_t4.experiments.__main__.build_parser().parse_args(argv),
    "sb3_t4.tabular": sb3_t4.tabular.__main__.parse_args,
    "sb3_t4.tabular.theorem1_report": lambda argv: sb3_t4.tabular.theorem1_report.build_parser().parse_args(argv),
}
COMMAND = re.compile(r"python -m (sb3_t4[\w.]*)(?=[\s`]|$)")
PLACEHOLDER = re.compile(r"^[A-Z][A-Z0-9_]*\]?$|^\[|\.\.\.|<[^>]+>")  # N, COMMIT, [--seeds N], ..., <dir>
SHELL_OPERATORS = {"&", "|", ";", "&&", "||", ")", "<"}


def documented_files() -> list[Path]:
    patterns = ["README.md", "docs/**/*.md", "docs/**/*.rst", "benchmarks/**/*.md", "benchmarks/**/*.sh"]
    patterns += ["benchmarks/**/*.py", "sb3_t4/**/*.py"]
    files = {path for pattern in patterns for path in ROOT.glob(pattern)}
    return sorted(path for path in files if "_build" not in path.parts)


def commands(text: str) -> list[tuple[int, str, list[str]]]:
    """``(line, module, argv)`` of every command of ``text`` that this file checks (see the module's docstring)."""
    found = []
    lines = text.split("\n")
    for number, line in enumerate(lines, 1):
        match = COMMAND.search(line)
        if match is None:
            continue
        module, at = match.group(1), match.start()
        command = line[match.end() :]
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
        if module == "sb3_t4.experiments" and (not argv or argv[0] not in sb3_t4.experiments.__main__.SUBCOMMANDS):
            continue  # output (``run: error: ...``) or prose
        if not any(word.startswith("--") for word in argv) or any(PLACEHOLDER.search(word) for word in argv):
            continue
        found.append((number, module, argv))
    return found


def parse_error(module: str, argv: list[str]) -> str | None:
    """What ``python -m MODULE`` says of ``argv`` (without running it), or None when it parses."""
    if module not in PARSERS:
        return f"{module} is not a command line of the package (one of {', '.join(PARSERS)})"
    said = io.StringIO()
    try:
        with contextlib.redirect_stderr(said), contextlib.redirect_stdout(io.StringIO()):
            PARSERS[module](argv)
    except SystemExit as exit:
        if exit.code:
            return said.getvalue().strip().splitlines()[-1]
    return None


def test_every_documented_command_parses():
    checked, wrong = 0, []
    for path in documented_files():
        for number, module, argv in commands(path.read_text()):
            checked += 1
            error = parse_error(module, argv)
            if error is not None:
                wrong.append(f"{path.relative_to(ROOT)}:{number}: python -m {module} {shlex.join(argv)}\n    {error}")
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
        ("``python -m sb3_t4.tabular.theorem1_report --out x [--seeds N]``", None),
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
    assert (found[0][2] if found else None) == expected


def test_a_wrong_option_or_module_is_reported():
    run = ["run", "--preset", "walker"]
    assert "unrecognized arguments: --workers 2" in parse_error("sb3_t4.experiments", [*run, "--workers", "2"])
    assert parse_error("sb3_t4.experiments", [*run, "--n-jobs", "2"]) is None
    assert "invalid choice: 'tq4'" in parse_error("sb3_t4", ["--operator", "tq4"])
    assert parse_error("sb3_t4.tabular", ["--env", "CliffWalking-v1", "--out", "x"]) is None
    assert "--gamma must be in [0, 1)" in parse_error("sb3_t4.tabular", ["--gamma", "1.5"])
    assert parse_error("sb3_t4.tabular.theorem1_report", ["--out", "x", "--seeds", "2"]) is None
    # a module that computes only (its command line moved): named, not parsed
    assert "not a command line of the package" in parse_error("sb3_t4.tabular.theorem1", ["--out", "x"])
    assert commands("run `python -m sb3_t4.tabular.theorem1 --out benchmarks/tabular` to")[0][1] == "sb3_t4.tabular.theorem1"


def test_the_compute_only_module_names_the_command_line(tmp_path):
    result = subprocess.run(
        [sys.executable, "-m", "sb3_t4.tabular.theorem1", "--out", str(tmp_path)], capture_output=True, text=True, timeout=120
    )
    assert result.returncode == 1 and "python -m sb3_t4.tabular.theorem1_report" in result.stderr
    assert not any(tmp_path.iterdir())


ZOO_COMMAND = re.compile(r"python -m rl_zoo3\.(?:train|enjoy|record_video)\b[^`\n]*?(?:--algo|-a)\s+([A-Za-z0-9_]+)")


def test_every_documented_zoo_command_names_an_algorithm_the_zoo_knows():
    """``python -m rl_zoo3.train --algo NAME`` (and ``enjoy``): NAME is in RL Zoo's ``ALGOS`` once sb3_t4 registered."""
    from rl_zoo3.utils import ALGOS

    from sb3_t4.zoo import register

    register()
    named, unknown = 0, []
    for path in documented_files():
        for number, line in enumerate(path.read_text().split("\n"), 1):
            for match in ZOO_COMMAND.finditer(line):
                named += 1
                if match.group(1) not in ALGOS and not PLACEHOLDER.search(match.group(1)):
                    unknown.append(f"{path.relative_to(ROOT)}:{number}: --algo {match.group(1)}")
    assert not unknown, "\n".join(unknown)
    assert named >= 20, f"only {named} documented zoo commands found"


def test_the_zoo_commands_read_from_text():
    text = "run `python -m rl_zoo3.train --algo sac_t5 --env Walker2d-v5` then python -m rl_zoo3.enjoy -a dqn_t4 -f logs"
    assert [match.group(1) for match in ZOO_COMMAND.finditer(text)] == ["sac_t5", "dqn_t4"]
