"""
What every report of the project stamps on its figures and tables: package versions, the hardware, Markdown tables;
and the section of a shared report that one script owns.

Standard library only (the packages are looked up, not imported), so any layer may use it: the experiments runner and
analysis, the tabular lab and the benchmark scripts.
"""

from __future__ import annotations

import os
import platform
from collections.abc import Iterable, Sequence
from importlib import metadata
from pathlib import Path
from typing import Any

__all__ = [
    "PACKAGES",
    "cpu_model",
    "hardware",
    "markdown_table",
    "memory_gib",
    "produced_by",
    "version_line",
    "versions",
    "write_marked_section",
]

#: Packages whose versions a benchmark records (those installed; distribution names).
PACKAGES = (
    "sb3_t4",
    "stable-baselines3",
    "sb3-contrib",
    "rl_zoo3",
    "torch",
    "gymnasium",
    "mujoco",
    "numpy",
    "rliable",
)


def versions(packages: Iterable[str] = PACKAGES) -> dict[str, str]:
    """Python's version and those of the installed ``packages`` (missing ones are left out)."""
    found = {"python": platform.python_version()}
    for package in packages:
        try:
            found[package] = metadata.version(package)
        except metadata.PackageNotFoundError:
            pass
    return found


def version_line(packages: Iterable[str] = PACKAGES) -> str:
    """:func:`versions` as one line: ``python 3.11.7, sb3_t4 0.1.0, ...``."""
    return ", ".join(f"{name} {version}" for name, version in versions(packages).items())


def cpu_model() -> str:
    """The CPU's model name (``/proc/cpuinfo`` where available, else what :mod:`platform` says)."""
    try:
        with open("/proc/cpuinfo") as file:
            for line in file:
                if line.lower().startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine() or "unknown CPU"


def memory_gib() -> float | None:
    """Total memory in GiB (``/proc/meminfo``), ``None`` where unknown."""
    try:
        with open("/proc/meminfo") as file:
            for line in file:
                if line.startswith("MemTotal:"):
                    return int(line.split()[1]) / 1024**2
    except (OSError, ValueError, IndexError):
        pass
    return None


def hardware() -> str:
    """CPU model, logical core count and operating system, in one line."""
    return f"{cpu_model()}, {os.cpu_count()} CPU(s), {platform.system()} {platform.release()}"


def markdown_table(header: Sequence[Any], rows: Iterable[Sequence[Any]], align: Sequence[str] | None = None) -> str:
    """
    A Markdown table; cells are written with ``str`` and their pipes escaped.

    :param align: one of ``"l"``, ``"r"``, ``"c"`` per column (default: left, as Markdown renders it)
    """

    def cell(value: Any) -> str:
        return str(value).replace("|", "\\|")

    rules = {"l": "---", "r": "---:", "c": ":---:"}
    separator = [rules[a] for a in align] if align else ["---"] * len(header)
    lines = ["| " + " | ".join(cell(h) for h in header) + " |", "|" + "|".join(separator) + "|"]
    lines += ["| " + " | ".join(cell(value) for value in row) + " |" for row in rows]
    return "\n".join(lines)


def produced_by(title: str, command: str) -> list[str]:
    """The opening lines of a Markdown report: its title and the command that wrote it, in a code block."""
    return [f"# {title}", "", "Produced by", "", "```", command, "```", ""]


def write_marked_section(path: Path, markers: tuple[str, str], title: str, tables: str, append: bool = False) -> None:
    """
    ``tables`` under ``title`` as the section of ``path`` between the ``markers`` (begin, end), which one script owns
    in a report that others write too; with ``append``, added after the section's tables instead. Every byte outside
    the markers stays as it was; a file without them gets the section at its end.
    """
    begin, end = markers
    previous = path.read_text() if path.exists() else ""
    if begin in previous and end in previous:
        head, rest = previous.split(begin, 1)
        old, tail = rest.split(end, 1)
        body = old.strip("\n") + "\n\n" + tables if append else f"{title}\n\n{tables}"
    else:
        head, tail = previous.rstrip("\n") + "\n\n", "\n"
        body = f"{title}\n\n{tables}"
    path.write_text(f"{head}{begin}\n\n{body.strip(chr(10))}\n\n{end}{tail}")
