"""Shared by the book's tests: build a Jupyter Book, and say which chapter and cell broke a failed build.

The book build is the one run of the chapters in `make test`: Jupyter Book executes every page
(`execute_notebooks: force`) and stops at the first failing cell (`raise_on_error`). Its own report is a
Sphinx traceback of a hundred lines; :func:`failure_message` turns it into the chapter's file, the cell's
number and line (as `syndist export` counts them: the `# %%` cells of the file from 1) and the cell's error.
"""

from __future__ import annotations

import contextlib
import difflib
import os
import re
import signal
import subprocess
import sys
import time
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


def _command(source: Path) -> list[str]:
    jupyter_book = Path(sys.executable).with_name("jupyter-book")
    return [str(jupyter_book), "build", "--all", str(source), "--path-output", str(source)]


def _environment(threads: int | None = None) -> dict[str, str]:
    """The build's environment: this one without MPLBACKEND (a kernel started with MPLBACKEND=Agg, as
    scripts and notebook runners often set it, shows no figure), and with ``threads`` intra-op threads per
    kernel when given (``OMP_NUM_THREADS``, which PyTorch and ``choose_threads`` read)."""
    environment = {name: value for name, value in os.environ.items() if name != "MPLBACKEND"}
    if threads is not None:
        environment["OMP_NUM_THREADS"] = environment["MKL_NUM_THREADS"] = str(threads)
    return environment


def build_book(source: Path, timeout: float = 1800) -> subprocess.CompletedProcess:
    """`jupyter-book build --all source` into `source/_build`, as `make book` does; its output captured."""
    return subprocess.run(_command(source), capture_output=True, text=True, timeout=timeout, env=_environment())


class BackgroundBuild:
    """The same build as :func:`build_book`, started now and read later, so that other work runs beside it.

    The build is a process of its own (Sphinx and one kernel per chapter), its kernels on ``threads``
    intra-op threads each, so on a two-core machine the rest of a test session runs on the other core
    meanwhile: a kernel that spun two threads beside the tests would wait for a scheduler time slice at
    every parallel operator (chapter 09's thirty training steps took 81 s that way, 16 s on one thread).
    Its output goes to `log` (a pipe nobody reads would fill and stop the build).

    Args:
        source: the book's root (holding `_config.yml` and `_toc.yml`).
        log: the file that receives the build's output.
        timeout: seconds after which :meth:`wait` stops the build and reports it as failed.
        threads: intra-op threads of each chapter's kernel (``OMP_NUM_THREADS``); None leaves PyTorch's
            choice.
    """

    def __init__(self, source: Path, log: Path, timeout: float = 1800, threads: int | None = 1):
        log.parent.mkdir(parents=True, exist_ok=True)
        self.log, self.timeout, self.started = log, timeout, time.monotonic()
        with open(log, "w", encoding="utf-8") as out:
            # A session of its own: stop() ends the kernels with the build.
            self.process = subprocess.Popen(_command(source), stdout=out, stderr=subprocess.STDOUT, text=True,
                                            env=_environment(threads), start_new_session=True)
        self.seconds: float | None = None

    def running(self) -> bool:
        """Whether the build is still going (it does not wait)."""
        if self.process.poll() is None:
            return True
        if self.seconds is None:
            self.seconds = time.monotonic() - self.started
        return False

    def wait(self) -> subprocess.CompletedProcess:
        """Wait for the build (at most what is left of `timeout`) and return it as :func:`build_book` does."""
        left = self.timeout - (time.monotonic() - self.started)
        try:
            returncode = self.process.wait(timeout=max(left, 0.0))
        except subprocess.TimeoutExpired:
            self.stop()
            returncode = -1
        self.running()
        output = self.log.read_text(encoding="utf-8", errors="replace")
        if returncode == -1:
            output += f"\nRuntimeError: the book build did not finish in {self.timeout:g} s\n"
        return subprocess.CompletedProcess(self.process.args, returncode, output, "")

    def stop(self) -> None:
        """End the build and its kernels (a session that stops early leaves nothing running)."""
        if self.process.poll() is None:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(self.process.pid, signal.SIGTERM)
            try:
                self.process.wait(timeout=10)
            except subprocess.TimeoutExpired:
                with contextlib.suppress(ProcessLookupError):
                    os.killpg(self.process.pid, signal.SIGKILL)
                self.process.wait()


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
