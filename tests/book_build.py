"""Shared by the book's tests: build a Jupyter Book, and say which chapter and cell broke a failed build.

The book build is the one run of the chapters in `make test`: Jupyter Book executes every page
(`execute_notebooks: force`) and stops at the first failing cell (`raise_on_error`). Its own report is a
Sphinx traceback of a hundred lines; :func:`failure_message` turns it into the chapter's file, the cell's
number and line (as `syndist export` counts them: the `# %%` cells of the file from 1) and the cell's error.
"""

from __future__ import annotations

import difflib
import os
import re
import subprocess
import sys
from pathlib import Path

from syndist.literate import read_chapter_file

ANSI = re.compile(r"\x1b\[[0-9;]*[A-Za-z]")
FAILED_NOTEBOOK = re.compile(r"^myst_nb\S*ExecutionError: (?P<path>\S+\.py)\s*$", flags=re.MULTILINE)
ERROR_LINE = re.compile(r"^(?:[\w.]+\.)?\w+(?:Error|Exception): .+$", flags=re.MULTILINE)
FAILED_CELL = re.compile(
    r"CellExecutionError: An error occurred while executing the following cell:\n-{18}\n(?P<source>.*?)\n-{18}\n"
    r"(?P<traceback>.*?)(?:\n\s*\nThe above exception was the direct cause|\Z)",
    flags=re.DOTALL,
)
TRACEBACK_CHARS = 3000


def build_book(source: Path, timeout: float = 1800) -> subprocess.CompletedProcess:
    """`jupyter-book build --all source` into `source/_build`, as `make book` does; its output captured."""
    jupyter_book = Path(sys.executable).with_name("jupyter-book")
    # A kernel started with MPLBACKEND=Agg (as scripts and notebook runners often set it) shows no figure.
    env = {name: value for name, value in os.environ.items() if name != "MPLBACKEND"}
    return subprocess.run([str(jupyter_book), "build", "--all", str(source), "--path-output", str(source)],
                          capture_output=True, text=True, timeout=timeout, env=env)


def _failed_cell(chapter: Path, source: str):
    """The cell of `chapter` whose code (directive lines removed) is `source`, or the closest one."""
    cells = [c for c in read_chapter_file(chapter).cells if c.kind == "code"]
    wanted = source.strip("\n")
    for cell in cells:
        if cell.source.strip("\n") == wanted:
            return cell
    # jupytext turns a commented magic (`# %time`) into a magic: compare the text, not the bytes.
    ratio = {id(c): difflib.SequenceMatcher(None, c.source, wanted).ratio() for c in cells}
    best = max(cells, key=lambda c: ratio[id(c)], default=None)
    return best if best is not None and ratio[id(best)] > 0.8 else None


def failure_message(output: str, source: Path) -> str:
    """What a failed `jupyter-book build` of the book at `source` says, read for a person: the chapter that
    failed (its path under `source`), the cell (number and line in the `.py` file), its code and its error,
    or the end of the build's output when no chapter failed (a broken configuration, a Sphinx error)."""
    text = ANSI.sub("", output)
    notebook = FAILED_NOTEBOOK.search(text)
    if notebook is None:
        return "the book does not build:\n" + text[-4000:]
    chapter = Path(notebook["path"])
    name = chapter.relative_to(source).as_posix() if chapter.is_relative_to(source) else str(chapter)
    failed = FAILED_CELL.search(text)
    if failed is None:  # a cell that timed out, a kernel that died: the errors, each once
        errors = [e for e in dict.fromkeys(ERROR_LINE.findall(text)) if not e.startswith(("myst_nb", "RuntimeError"))]
        return f"{name} does not execute: " + ("\n".join(errors) or text[-TRACEBACK_CHARS:])
    cell = _failed_cell(chapter, failed["source"]) if chapter.is_file() else None
    where = f"{name}, cell {cell.index} (line {cell.line})" if cell is not None else name
    traceback = failed["traceback"].strip("\n")
    error = next((line for line in reversed(traceback.splitlines()) if line.strip()), "")
    code = "\n".join("    " + line for line in failed["source"].splitlines())
    return (f"{where} fails: {error}\n{code}\n\n{traceback[-TRACEBACK_CHARS:]}")
