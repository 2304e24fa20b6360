"""The literate machinery: chapters in ``book/`` are the source of the package ``syndist``.

Hand-written (one of the two modules that are not generated). It does three things:

* **export**: read every ``book/NN_topic.py`` chapter and ``book/x_topic.py`` appendix (jupytext py:percent)
  and write the code cells marked
  ``#| export`` into ``syndist/<module>.py``, with a header naming the chapter to edit and a marker before
  each cell pointing back to it;
* **exercise templates**: write each learner's ``exercises/NN_topic.py`` from its solution in
  ``exercises/solutions/`` by replacing every ``### BEGIN SOLUTION`` … ``### END SOLUTION`` block with
  ``raise NotImplementedError``;
* **read** a chapter for Jupyter Book (``read_chapter``), stripping the ``#|`` directive lines and tagging
  ``#| hide`` cells ``remove-cell``.

Directives (nbdev's spelling), on the first lines of a code cell:

``#| default_exp camera``   once per chapter: the module that ``#| export`` cells go to;
``#| export``                send this cell to the chapter's default module;
``#| export losses``         send this cell to another module (dots make sub-packages: ``models.pose``);
``#| hide``                  run the cell, but keep it (code and output) out of the rendered page;
``#| echo: false``           run the cell and show its output (a figure), but not its code.

``syndist export --check`` exits non-zero, naming the file, when anything on disk differs from what the
chapters produce, including a stale module that no chapter exports.
"""

from __future__ import annotations

import difflib
import re
from dataclasses import dataclass, field
from pathlib import Path

PACKAGE = "syndist"
HAND_WRITTEN = frozenset({"literate.py", "cli.py"})
CELL_MARKER = re.compile(r"^# %%(?P<rest>.*)$")
DIRECTIVE = re.compile(r"^#\|\s*(?P<name>[a-z_]+):?\s*(?P<arg>\S*)\s*$")
MODULE_NAME = re.compile(r"^[a-z_][a-z0-9_]*(\.[a-z_][a-z0-9_]*)*$")
KNOWN_DIRECTIVES = frozenset({"default_exp", "export", "hide", "echo"})
BEGIN_SOLUTION = "### BEGIN SOLUTION"
END_SOLUTION = "### END SOLUTION"


class ExportError(ValueError):
    """A chapter or exercise that cannot be exported; the message names the file and the line."""


@dataclass(frozen=True)
class Cell:
    """One cell of a py:percent file.

    Attributes:
        kind: ``"code"`` or ``"markdown"`` (also ``"raw"``).
        index: position of the cell in the file, counting from 1 (the cells a reader sees in Jupyter).
        line: line number of the cell's ``# %%`` marker, counting from 1.
        directives: ``(name, argument)`` pairs read from the cell's leading ``#|`` lines.
        source: the cell's code without its directive lines and without trailing blank lines.
    """

    kind: str
    index: int
    line: int
    directives: tuple[tuple[str, str], ...]
    source: str


@dataclass
class Chapter:
    path: Path
    default_exp: str | None
    cells: list[Cell] = field(default_factory=list)


def _split_directives(lines: list[str], where: str) -> tuple[tuple[tuple[str, str], ...], list[str]]:
    """Split the leading ``#|`` lines of a code cell from its body."""
    directives: list[tuple[str, str]] = []
    body_start = 0
    for i, text in enumerate(lines):
        if not text.strip():
            if directives:
                body_start = i + 1
                continue
            break
        if not text.startswith("#|"):
            break
        match = DIRECTIVE.match(text)
        if match is None or match["name"] not in KNOWN_DIRECTIVES:
            raise ExportError(
                f"{where}: unknown directive {text.strip()!r}; expected one of "
                + ", ".join(f"'#| {d}'" for d in sorted(KNOWN_DIRECTIVES))
            )
        directives.append((match["name"], match["arg"]))
        body_start = i + 1
    return tuple(directives), lines[body_start:]


def parse_percent(text: str, path: Path) -> list[Cell]:
    """Parse a jupytext py:percent file into cells.

    Args:
        text: the file's content.
        path: the file's path, used in error messages only.

    Returns:
        The cells after the file's header (the header before the first ``# %%`` is not a cell).
    """
    lines = text.splitlines()
    starts = [i for i, line in enumerate(lines) if CELL_MARKER.match(line)]
    cells = []
    for index, start in enumerate(starts, start=1):
        end = starts[index] if index < len(starts) else len(lines)
        rest = CELL_MARKER.match(lines[start])["rest"]
        kind = "markdown" if "[markdown]" in rest else "raw" if "[raw]" in rest else "code"
        body = lines[start + 1 : end]
        directives: tuple[tuple[str, str], ...] = ()
        if kind == "code":
            directives, body = _split_directives(body, f"{path}:{start + 1}")
        while body and not body[-1].strip():
            body.pop()
        cells.append(Cell(kind, index, start + 1, directives, "\n".join(body)))
    return cells


def read_chapter_file(path: Path) -> Chapter:
    """Read one chapter and check its directives.

    Raises:
        ExportError: two ``default_exp``, an ``export`` with no module to go to, a bad module name.
    """
    cells = parse_percent(path.read_text(encoding="utf-8"), path)
    default_exp = None
    for cell in cells:
        for name, arg in cell.directives:
            where = f"{path}:{cell.line}"
            if name == "default_exp":
                if default_exp is not None:
                    raise ExportError(f"{where}: a second '#| default_exp' (the first named {default_exp!r})")
                if not MODULE_NAME.match(arg):
                    raise ExportError(f"{where}: '#| default_exp' needs a module name like 'camera', got {arg!r}")
                default_exp = arg
            elif name == "export" and arg and not MODULE_NAME.match(arg):
                raise ExportError(f"{where}: '#| export {arg}' is not a module name like 'models.pose'")
            elif name == "hide" and arg:
                raise ExportError(f"{where}: '#| hide' takes no argument, got {arg!r}")
            elif name == "echo" and arg not in {"true", "false"}:
                raise ExportError(f"{where}: '#| echo:' takes true or false, got {arg!r}")
    chapter = Chapter(path, default_exp, cells)
    for cell in cells:
        for name, arg in cell.directives:
            if name == "export" and not arg and default_exp is None:
                raise ExportError(f"{path}:{cell.line}: '#| export' with no module and no '#| default_exp'")
    return chapter


def _module_path(package_dir: Path, module: str) -> Path:
    return package_dir.joinpath(*module.split(".")).with_suffix(".py")


def _header(chapters: list[str]) -> str:
    sources = " and ".join(chapters)
    first = f"# AUTOGENERATED by `syndist export` from {sources}: do not edit this file.\n"
    if len(first) > 121:  # a chapter and an appendix: one source a line, within the 120-column limit
        first = "# AUTOGENERATED by `syndist export` from " + " and\n#   ".join(chapters) + ": do not edit this file.\n"
    return (
        first +
        "# Edit the chapter, then run `syndist export`; `syndist export --check` fails while they differ.\n"
    )


def _init_source(package: str, is_root: bool) -> str:
    text = _header(["the chapters in book/"])
    if is_root:
        text += (
            '"""syndist: SynDistNet rebuilt from first principles, as a course and a package.\n\n'
            "Each module is exported from a chapter of the book; import the modules you need, e.g.\n"
            "``from syndist.camera import FisheyeCamera``.\n"
            '"""\n\n'
            "from importlib.metadata import PackageNotFoundError, version\n\n"
            "try:\n"
            f'    __version__ = version("{PACKAGE}")\n'
            "except PackageNotFoundError:  # running from a source tree that was never installed\n"
            '    __version__ = "0.0.0"\n'
        )
    else:
        text += f'"""The {package} sub-package of syndist (exported from the chapters)."""\n'
    return text


def chapter_files(root: Path) -> list[Path]:
    """The book's source files in reading order: chapters ``book/NN_topic.py``, then appendices ``book/x_topic.py``.

    An appendix (one lower-case letter, ``a_synthetic_world.py``) exports like a chapter; its cells come after
    the chapters' in a module they share, so a chapter that uses an appendix's names imports them from the
    package rather than relying on the module's order.
    """
    book = root / "book"
    return sorted(book.glob("[0-9][0-9]_*.py")) + sorted(book.glob("[a-z]_*.py"))


def export_sources(root: Path) -> dict[Path, str]:
    """What the chapters and exercise solutions produce, file by file.

    Args:
        root: the repository root (holding ``book/``, ``syndist/``, ``exercises/``).

    Returns:
        A map from each generated file's path to its full text.
    """
    package_dir = root / PACKAGE
    modules: dict[str, list[tuple[Path, Cell]]] = {}
    for chapter_path in chapter_files(root):
        chapter = read_chapter_file(chapter_path)
        for cell in chapter.cells:
            for name, arg in cell.directives:
                if name == "export":
                    modules.setdefault(arg or chapter.default_exp, []).append((chapter_path, cell))
    outputs: dict[Path, str] = {}
    packages = {""}
    for module, cells in sorted(modules.items()):
        if module.split(".")[-1] in {"literate", "cli", "__init__"} and "." not in module:
            raise ExportError(f"{cells[0][0]}: module {module!r} is hand-written or reserved; choose another name")
        parts = module.split(".")
        for depth in range(1, len(parts)):
            packages.add(".".join(parts[:depth]))
        chapter_names = list(dict.fromkeys(p.relative_to(root).as_posix() for p, _ in cells))
        text = _header(chapter_names)
        for chapter_path, cell in cells:
            rel = chapter_path.relative_to(root).as_posix()
            # The cell's index, not its line: adding a line to a chapter should not rewrite every marker below.
            text += f"\n\n# %% {rel}, cell {cell.index}\n{cell.source}\n"
        outputs[_module_path(package_dir, module)] = text
    for package in packages:
        init = package_dir.joinpath(*package.split(".")) / "__init__.py" if package else package_dir / "__init__.py"
        outputs[init] = _init_source(package, is_root=not package)
    for solution in sorted((root / "exercises" / "solutions").glob("[0-9][0-9]_*.py")):
        outputs[root / "exercises" / solution.name] = exercise_template(solution.read_text(encoding="utf-8"), solution)
    return outputs


def exercise_template(text: str, path: Path) -> str:
    """Turn an exercise solution into the learner's template.

    Each block between ``### BEGIN SOLUTION`` and ``### END SOLUTION`` (marker lines included) becomes one
    ``raise NotImplementedError`` line at the indentation of the ``BEGIN`` marker, and a comment after the
    jupytext header says where the file comes from.

    Raises:
        ExportError: unbalanced markers, or a file with no solution block at all.
    """
    out: list[str] = []
    inside_since: int | None = None
    blocks = 0
    for number, line in enumerate(text.splitlines(), start=1):
        stripped = line.strip()
        if stripped.startswith(BEGIN_SOLUTION):
            if inside_since is not None:
                raise ExportError(f"{path}:{number}: '{BEGIN_SOLUTION}' inside the block opened at line {inside_since}")
            inside_since = number
            indent = line[: len(line) - len(line.lstrip())]
            out.append(f"{indent}raise NotImplementedError  # your code here")
            blocks += 1
        elif stripped.startswith(END_SOLUTION):
            if inside_since is None:
                raise ExportError(f"{path}:{number}: '{END_SOLUTION}' with no '{BEGIN_SOLUTION}' before it")
            inside_since = None
        elif inside_since is None:
            out.append(line)
    if inside_since is not None:
        raise ExportError(f"{path}:{inside_since}: '{BEGIN_SOLUTION}' is never closed")
    if blocks == 0:
        raise ExportError(f"{path}: no '{BEGIN_SOLUTION}' block; an exercise needs at least one")
    notice = (
        f"# Generated from exercises/solutions/{path.name} by `syndist export`: edit the solution, not this file.\n"
    )
    # Put the notice after the jupytext header (which must stay first), or at the top if there is none.
    body = "\n".join(out) + "\n"
    header_end = re.search(r"^# ---\n(?:#.*\n)*?# ---\n", body, flags=re.MULTILINE)
    if header_end and header_end.start() == 0:
        return body[: header_end.end()] + "\n" + notice + body[header_end.end() :]
    return notice + body


def _managed_files(root: Path) -> set[Path]:
    """Files on disk that the exporter owns: every package module but the hand-written ones, and templates."""
    package_dir = root / PACKAGE
    owned = {p for p in package_dir.rglob("*.py") if p.parent != package_dir or p.name not in HAND_WRITTEN}
    owned |= set((root / "exercises").glob("[0-9][0-9]_*.py"))
    return owned


@dataclass(frozen=True)
class Difference:
    path: Path
    reason: str
    diff: str = ""


def differences(root: Path) -> list[Difference]:
    """Compare what the chapters export with what is on disk."""
    expected = export_sources(root)
    found: list[Difference] = []
    for path, text in sorted(expected.items()):
        if not path.exists():
            found.append(Difference(path, "missing"))
            continue
        current = path.read_text(encoding="utf-8")
        if current != text:
            diff = "".join(
                difflib.unified_diff(
                    current.splitlines(keepends=True),
                    text.splitlines(keepends=True),
                    fromfile=f"{path} (on disk)",
                    tofile=f"{path} (from the chapters)",
                    n=1,
                )
            )
            found.append(Difference(path, "differs from the chapters", diff))
    for path in sorted(_managed_files(root) - set(expected)):
        found.append(Difference(path, "stale: no chapter exports it"))
    return found


def export(root: Path, check: bool = False) -> list[Difference]:
    """Write (or, with ``check``, only compare) every generated file.

    Args:
        root: the repository root.
        check: compare only; write nothing.

    Returns:
        The differences found before writing (empty when the tree was already in sync).
    """
    found = differences(root)
    if check:
        return found
    expected = export_sources(root)
    for item in found:
        if item.reason.startswith("stale"):
            item.path.unlink()
        else:
            item.path.parent.mkdir(parents=True, exist_ok=True)
            item.path.write_text(expected[item.path], encoding="utf-8")
    return found


def find_root(start: Path | None = None) -> Path:
    """The repository root: the nearest folder above ``start`` holding ``book/`` and ``pyproject.toml``."""
    here = (start or Path.cwd()).resolve()
    for folder in (here, *here.parents):
        if (folder / "book").is_dir() and (folder / "pyproject.toml").is_file():
            return folder
    raise ExportError(f"no repository root (a folder with book/ and pyproject.toml) at or above {here}")


def read_chapter(text: str):
    """Jupyter Book reader (``nb_custom_formats``): a py:percent chapter as a notebook.

    Directive lines are removed from code cells; a ``#| hide`` cell gets the ``remove-cell`` tag (it runs but
    does not show) and an ``#| echo: false`` cell the ``remove-input`` tag (its output shows, its code does
    not). Needs jupytext (a development dependency).
    """
    import jupytext

    notebook = jupytext.reads(text, fmt="py:percent")
    for cell in notebook.cells:
        if cell.cell_type != "code":
            continue
        lines = cell.source.splitlines()
        directives, body = _split_directives(lines, "chapter")
        hidden, no_echo = ("hide", "") in directives, ("echo", "false") in directives
        tag = "remove-cell" if hidden else "remove-input" if no_echo else None
        if tag:
            tags = cell.metadata.setdefault("tags", [])
            if tag not in tags:
                tags.append(tag)
        cell.source = "\n".join(body).strip("\n")
    return notebook


def write_notebooks(root: Path, out: Path) -> list[Path]:
    """Convert the chapters and the exercise solutions to ``.ipynb`` under ``out`` (for nbval).

    Writes ``out/book/NN_topic.ipynb`` and ``out/exercises/NN_topic.ipynb``. Needs jupytext.
    """
    import jupytext

    written = []
    sources = [("book", p) for p in chapter_files(root)]
    sources += [("exercises", p) for p in sorted((root / "exercises" / "solutions").glob("[0-9][0-9]_*.py"))]
    for folder, path in sources:
        notebook = jupytext.reads(path.read_text(encoding="utf-8"), fmt="py:percent")
        notebook.metadata["kernelspec"] = {"name": "python3", "display_name": "Python 3", "language": "python"}
        target = out / folder / f"{path.stem}.ipynb"
        target.parent.mkdir(parents=True, exist_ok=True)
        jupytext.write(notebook, target, fmt="ipynb")
        written.append(target)
    return written


if __name__ == "__main__":  # python -m syndist.literate notebooks OUT
    import sys

    if len(sys.argv) != 3 or sys.argv[1] != "notebooks":
        sys.exit("usage: python -m syndist.literate notebooks OUT_DIR")
    for written_path in write_notebooks(find_root(), Path(sys.argv[2])):
        print(written_path)
