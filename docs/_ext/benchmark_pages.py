"""
The committed benchmark reports on the site, from the files themselves.

Each page of ``docs/benchmarks/`` includes one Markdown file of ``benchmarks/`` (``{include}``); no copy of a report
is committed under ``docs/``. When Sphinx reads such a file (the ``include-read`` event), :func:`render_report`
rewrites, in the text it is about to parse and nowhere else:

- every PNG of the report's folder that the text names (```x.png```, ``*x.png*``, ``[x](x.png)``) into a figure,
  placed under the bullet that lists it (a "Files" list) or after the paragraph that first names it, and every
  mention into a link to that figure;
- every Markdown link to a file of the repository into a link that works on the site: to the page that renders it
  (``report.md``, a README, a page of ``docs/``; a ``notes.md`` that the report was analysed with goes to the
  report), or a download of the file itself (a CSV, a script);
- a ``- command: ...`` line into code, so that it reads and pastes as the command it is;
- headings that skip a level into consecutive ones.

``.. report-table:: <file> <heading>`` (:class:`ReportTable`) shows the first table under a heading of a report,
optionally only some of its rows, with the report and the command that wrote it; the algorithm pages and the
results page take their numbers from the reports this way.
"""

from __future__ import annotations

import re
import shlex
from dataclasses import dataclass
from pathlib import Path, PurePosixPath

ROOT = Path(__file__).resolve().parents[2]
DOCS = ROOT / "docs"
BENCHMARKS = ROOT / "benchmarks"

INCLUDE = re.compile(r"^```\{include\}\s+(\S+)", re.MULTILINE)
FENCE = re.compile(r"^\s*(```|~~~)")
LINK = re.compile(r"(?<!!)\[(?P<text>[^\]\n]+)\]\((?P<target>[^)\s]+)\)")
IMAGE = re.compile(r"!\[[^\]\n]*\]\((?P<target>[^)\s]+)\)")
PNG_MENTION = re.compile(r"(?P<mark>`|\*)(?P<name>[\w./-]+\.png)(?P=mark)")
CODE_FILE = re.compile(r"(?<![`\w])`(?P<name>[\w./-]+\.(?:csv|py|sh|json|yml|yaml|txt))`(?!`)")
HEADING = re.compile(r"^(#{1,6}) ")
BULLET = re.compile(r"^(?P<indent>\s*)(?P<marker>[-*+]|\d+[.)])\s+")
COMMAND = re.compile(r"^(?P<head>\s*- command: )(?P<command>[^`\n]+?)\s*$", re.MULTILINE)
DOWNLOADS = {".csv", ".py", ".sh", ".json", ".yml", ".yaml", ".txt", ".png"}


def rendered_files() -> dict[Path, str]:
    """The repository file each page of ``docs/`` includes, mapped to the page's docname."""
    pages: dict[Path, str] = {}
    for page in sorted(DOCS.rglob("*.md")):
        if "_build" in page.parts:
            continue
        for target in INCLUDE.findall(page.read_text(encoding="utf-8")):
            docname = page.relative_to(DOCS).with_suffix("").as_posix()
            pages[(page.parent / target).resolve()] = docname
    return pages


def docs_page(path: Path) -> str | None:
    """The docname of ``path`` when it is a page of ``docs/`` itself."""
    try:
        relative = path.relative_to(DOCS)
    except ValueError:
        return None
    if path.suffix in {".rst", ".md"} and "_build" not in relative.parts and path.is_file():
        return relative.with_suffix("").as_posix()
    return None


def notes_of(report: Path) -> set[Path]:
    """The notes files a report was analysed with (``--notes`` of its ``command:`` line): their text is in it."""
    notes = set()
    match = COMMAND.search(report.read_text(encoding="utf-8")) if report.is_file() else None
    if match:
        try:
            words = shlex.split(match["command"])
        except ValueError:
            words = []
        notes = {(ROOT / words[i + 1]).resolve() for i, word in enumerate(words[:-1]) if word == "--notes"}
    return notes


def relative(path: Path, start: Path) -> str:
    """``path`` relative to the folder ``start``, with forward slashes (Sphinx paths)."""
    import os

    return PurePosixPath(Path(os.path.relpath(path, start)).as_posix()).as_posix()


def figure_label(docname: str, name: str) -> str:
    return re.sub(r"[^a-z0-9]+", "-", f"{docname}-{name}".lower()).strip("-")


@dataclass
class Context:
    """What rewriting one included file needs: where it lives, which page includes it, what the site renders."""

    source: Path  # the included file
    docname: str  # the page that includes it
    pages: dict[Path, str]  # rendered repository files -> docnames

    @property
    def page_dir(self) -> Path:
        return (DOCS / self.docname).parent

    def doc_link(self, target: Path, anchor: str) -> str | None:
        """A MyST link target for the page that renders ``target``, or None."""
        docname = self.pages.get(target) or docs_page(target)
        if docname is None:
            for report, report_docname in self.pages.items():
                if report.name == "report.md" and target in notes_of(report):
                    docname = report_docname
                    break
        if docname is None:
            return None
        suffix = ".md" if (DOCS / f"{docname}.md").exists() else ".rst"
        link = relative(DOCS / f"{docname}{suffix}", self.page_dir)
        return f"{link}#{anchor}" if anchor and suffix == ".md" else link


def _strip_code(text: str) -> str:
    return text.replace("`", "").replace("*", "")


def _in_code(lines: list[str]) -> list[bool]:
    """Whether each line is a code fence or inside one."""
    code = [False] * len(lines)
    inside = False
    for i, line in enumerate(lines):
        if FENCE.match(line):
            code[i] = True
            inside = not inside
        else:
            code[i] = inside
    return code


def render_report(text: str, ctx: Context) -> str:
    """The Markdown ``text`` of ``ctx.source`` as its page shows it (module docstring)."""
    folder = ctx.source.parent
    lines = text.split("\n")
    code = _in_code(lines)

    # the PNGs named, in order of their first mention
    pngs: dict[str, Path] = {}
    embedded: set[str] = set()
    for i, line in enumerate(lines):
        if code[i]:
            continue
        for match in IMAGE.finditer(line):
            embedded.add((folder / match["target"]).resolve().name)
        names = [m["name"] for m in PNG_MENTION.finditer(line)]
        names += [m["target"] for m in LINK.finditer(line) if m["target"].endswith(".png")]
        for name in names:
            path = (folder / name).resolve()
            if path.is_file() and path.parent == folder.resolve() and path.name not in embedded:
                pngs.setdefault(path.name, path)
    labels = {name: figure_label(ctx.docname, name) for name in pngs}

    def figure(name: str, indent: str) -> list[str]:
        path = relative(pngs[name], ctx.page_dir)
        return [
            "",
            f"{indent}```{{figure}} {path}",
            f"{indent}:name: {labels[name]}",
            f"{indent}:alt: {name}",
            "",
            f"{indent}`{name}`",
            f"{indent}```",
            "",
        ]

    # where each figure goes: under the bullet that is only its name, else after the block that first names it
    placed: dict[int, list[str]] = {}
    homes: set[int] = set()  # the bullets a figure sits under: they keep the plain name
    todo = list(pngs)
    for i, line in enumerate(lines):
        if code[i]:
            continue
        match = BULLET.match(line)
        rest = line[match.end() :] if match else ""
        only = re.fullmatch(r"(`|\*)(?P<name>[\w./-]+\.png)\1(?::.*)?", rest.strip())
        if match and only and (folder / only["name"]).resolve().name in todo:
            name = (folder / only["name"]).resolve().name
            end = i
            content_indent = " " * match.end()
            while end + 1 < len(lines) and lines[end + 1].startswith(content_indent) and lines[end + 1].strip():
                end += 1
            placed.setdefault(end, []).extend(figure(name, content_indent))
            homes.add(i)
            todo.remove(name)
    for name in todo:
        first = next(
            i
            for i, line in enumerate(lines)
            if not code[i] and (f"`{name}`" in line or f"*{name}*" in line or f"({name})" in line)
        )
        start = first
        while start > 0 and lines[start - 1].strip() and not code[start - 1]:
            start -= 1
        end = first
        while end + 1 < len(lines) and lines[end + 1].strip() and not code[end + 1]:
            end += 1
        match = BULLET.match(lines[start])
        indent = " " * match.end() if match else re.match(r"\s*", lines[start]).group(0)
        placed.setdefault(end, []).extend(figure(name, indent))

    def link(match: re.Match) -> str:
        text, target = match["text"], match["target"]
        if re.match(r"[a-z]+:", target) or target.startswith("#"):
            return match.group(0)
        path_part, _, anchor = target.partition("#")
        path = (folder / path_part).resolve()
        if path.name in labels and path.parent == folder.resolve():
            return f"{{ref}}`{_strip_code(text)} <{labels[path.name]}>`"
        if path.is_dir() and (path / "README.md").is_file():
            path = path / "README.md"
        page = ctx.doc_link(path, anchor)
        if page is not None:
            return f"[{text}]({page})"
        if path.is_file() and path.suffix in DOWNLOADS:
            return f"{{download}}`{_strip_code(text)} <{relative(path, ctx.page_dir)}>`"
        where = ctx.source.relative_to(ROOT) if ROOT in ctx.source.parents else ctx.source
        raise ValueError(f"{where}: the link {match.group(0)} names no file of the repository")

    def mention(match: re.Match) -> str:
        name = (folder / match["name"]).resolve().name
        if name in labels and (folder / match["name"]).resolve().parent == folder.resolve():
            return f"{{ref}}`{name} <{labels[name]}>`"
        return match.group(0)

    def data_file(match: re.Match) -> str:
        path = (folder / match["name"]).resolve()
        if path.is_file():
            return f"{{download}}`{match['name']} <{relative(path, ctx.page_dir)}>`"
        return match.group(0)

    # headings that skip a level (a title, then ###) take the next free one, as the site's table of contents needs
    levels = sorted({len(m[1]) for i, line in enumerate(lines) if not code[i] and (m := HEADING.match(line))})
    depth = {level: rank + 1 for rank, level in enumerate(levels)}

    out: list[str] = []
    for i, line in enumerate(lines):
        if not code[i] and (m := HEADING.match(line)):
            line = "#" * depth[len(m[1])] + line[len(m[1]) :]
        if not code[i]:
            line = COMMAND.sub(lambda m: f"{m['head']}`{m['command']}`", line)
            line = LINK.sub(link, line)
            line = line if i in homes else PNG_MENTION.sub(mention, line)
            line = CODE_FILE.sub(data_file, line)
        out.append(line)
        out.extend(placed.get(i, []))
    return "\n".join(out)


def report_command(text: str) -> str | None:
    """The command a report starts with (``- command: ...`` or ``Command: `...```)."""
    match = COMMAND.search(text) or re.search(r"^Command\b[^\n]*?:\s*`(?P<command>[^`]+)`", text, flags=re.MULTILINE)
    return match["command"].strip() if match else None


def section_text(text: str, heading: str) -> str:
    """The text under a heading, up to the next heading of the same or a higher level."""
    match = re.search(rf"^(#+) {re.escape(heading)}\s*$", text, flags=re.MULTILINE)
    if match is None:
        return ""
    rest = text[match.end() :]
    end = re.search(rf"^#{{1,{len(match[1])}}} ", rest, flags=re.MULTILINE)
    return rest[: end.start()] if end else rest


def report_variants(text: str) -> dict[str, str]:
    """The variant ids of a report's "Runs" table, mapped to their labels (the first column of its tables)."""
    section = text.split("\n## Runs", 1)[-1].split("\n## ", 1)[0] if "\n## Runs" in text else ""
    return dict(re.findall(r"^\| `([\w-]+)` \| ([^|]+?) \|", section, flags=re.MULTILINE))


def report_table(text: str, heading: str) -> list[list[str]]:
    """The rows (header first) of the first Markdown table after the heading ``heading`` (any level)."""
    match = re.search(rf"^#+ {re.escape(heading)}\s*$", text, flags=re.MULTILINE)
    if match is None:
        raise ValueError(f"no heading {heading!r}")
    rows: list[list[str]] = []
    for line in text[match.end() :].lstrip("\n").split("\n"):
        if line.startswith("|"):
            cells = [cell.strip() for cell in line.strip().strip("|").split("|")]
            if not all(re.fullmatch(r":?-+:?", cell) for cell in cells):
                rows.append(cells)
        elif rows:
            break
        elif line.startswith("#"):
            break
    if not rows:
        raise ValueError(f"no table under the heading {heading!r}")
    return rows


def replicate_commands(command: str) -> list[str]:
    """From a report's ``analyze`` command: the ``run`` and ``analyze`` commands that reproduce it in ``logs/``."""
    words = shlex.split(command)
    if words[:3] != ["python", "-m", "sb3_t4.experiments"] or "analyze" not in words or "--preset" not in words:
        return [command]
    preset = words[words.index("--preset") + 1]
    log_dir = f"logs/{preset}"
    analyze = ["python", "-m", "sb3_t4.experiments", "analyze", "--log-dir", log_dir]
    skip = {"--log-dir", "--notes", "--out"}
    i = words.index("analyze") + 1
    while i < len(words):
        word = words[i]
        values = []
        j = i + 1
        while j < len(words) and not words[j].startswith("--"):
            values.append(words[j])
            j += 1
        if word not in skip:
            analyze += [word, *values]
        i = j
    analyze += ["--out", f"{preset}-report"]
    run = ["python", "-m", "sb3_t4.experiments", "run", "--preset", preset, "--n-jobs", "2", "--log-dir", log_dir]
    return [shlex.join(run), shlex.join(analyze)]


def setup(app) -> dict:
    from docutils import nodes
    from docutils.parsers.rst import directives
    from docutils.statemachine import StringList
    from sphinx.util.docutils import SphinxDirective

    pages = rendered_files()

    def on_include_read(app, relative_path, parent_docname, content):
        source = (Path(app.srcdir) / relative_path).resolve()
        if source.suffix == ".md" and BENCHMARKS in source.parents:
            # MyST passes the including page's file stem as ``parent_docname``; the environment knows its docname
            content[0] = render_report(content[0], Context(source, app.env.docname, pages))

    app.connect("include-read", on_include_read)

    class ReportTable(SphinxDirective):
        """
        ``.. report-table:: <path of a report, from this page> <heading>``: its first table under the heading.

        ``:rows:`` keeps only the rows whose first cell is one of these labels or variant ids (comma-separated),
        ``:columns:`` only these columns (their headers); ``:replicate:`` adds the commands that reproduce the report.
        """

        required_arguments = 2
        final_argument_whitespace = True
        option_spec = {"rows": directives.unchanged, "columns": directives.unchanged, "replicate": directives.flag}

        def run(self) -> list[nodes.Node]:
            _, path = self.env.relfn2path(self.arguments[0], self.env.docname)
            path = Path(path)
            self.env.note_dependency(str(path))
            text = path.read_text(encoding="utf-8")
            try:
                header, *rows = report_table(text, self.arguments[1])
            except ValueError as error:
                raise self.error(f"{path.relative_to(ROOT)}: {error}") from error
            if "rows" in self.options:
                variants = report_variants(text)
                wanted = [name.strip() for name in self.options["rows"].split(",")]
                labels = [variants.get(name, name) for name in wanted]
                missing = [name for name, label in zip(wanted, labels, strict=True) if label not in {row[0] for row in rows}]
                if missing:
                    raise self.error(f"{path.relative_to(ROOT)}, {self.arguments[1]!r}: no row {missing}")
                rows = [row for label in labels for row in rows if row[0] == label]
            if "columns" in self.options:
                names = [name.strip() for name in self.options["columns"].split(",")]
                missing = [name for name in names if name not in header]
                if missing:
                    raise self.error(f"{path.relative_to(ROOT)}, {self.arguments[1]!r}: no column {missing}")
                keep = [header.index(name) for name in names]
                header, rows = [header[i] for i in keep], [[row[i] for i in keep] for row in rows]
            docname = pages.get(path.resolve())
            source = f"``{path.relative_to(ROOT).as_posix()}``"
            where = f":doc:`{path.relative_to(ROOT).as_posix()} </{docname}>`" if docname else source
            lines = [
                ".. list-table::",
                "   :header-rows: 1",
                "   :class: report-table",
                "",
            ]
            for row in [header, *rows]:
                cells = [re.sub(r"(?<!`)`([^`]+)`(?!`)", r"``\1``", cell) or " " for cell in row]
                lines += [f"   * - {cells[0]}"] + [f"     - {cell}" for cell in cells[1:]]
            command = report_command(section_text(text, self.arguments[1])) or report_command(text)
            lines += ["", f'From {where}, section "{self.arguments[1]}"' + (", written by:" if command else ".")]
            if command:
                lines += ["", ".. code-block:: bash", "", f"   {command}"]
            if "replicate" in self.options and command:
                lines += ["", "How to replicate (the runs, then the report, under ``logs/``):", ""]
                lines += [".. code-block:: bash", ""] + [f"   {line}" for line in replicate_commands(command)]
            container = nodes.container()
            self.state.nested_parse(StringList(lines, source=str(path)), self.content_offset, container)
            return list(container.children)

    app.add_directive("report-table", ReportTable)
    return {"parallel_read_safe": True, "parallel_write_safe": True}
