"""Shared by tests/test_exercises.py and the session's hooks: run the exercises' notebooks, in the test's own
kernel or beside the other tests.

Every exercise case (its solution, its learner template, each typical wrong answer) is a notebook run whose
verdict :func:`run_case` gives. The cases take about 80 s of one core, most of it inside the kernel, so a
session starts :class:`ExerciseRuns` as soon as a core is free (`make unit`: when collection ends; `make
test`: once the book is built and its pages rendered): a helper thread runs the cases from the front of the
queue in a kernel of its own while the other tests run, and a test whose case has not started yet takes it
out of the queue and runs it itself. tests/test_exercises.py asks for its cases last to first, so the two
meet in the middle and no case runs twice.
"""

from __future__ import annotations

import copy
import importlib.util
import os
import shutil
import tempfile
import textwrap
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import jupytext
import nbclient
import nbformat
import pytest
from jupyter_core.utils import run_sync

ROOT = Path(__file__).resolve().parents[1]
SOLUTIONS = sorted((ROOT / "exercises" / "solutions").glob("[0-9][0-9]_*.py"))
TEMPLATES = sorted((ROOT / "exercises").glob("[0-9][0-9]_*.py"))
WRONG_ANSWER_FOLDER = Path(__file__).resolve().parent / "wrong_answers"

BEGIN_SOLUTION = "### BEGIN SOLUTION"
END_SOLUTION = "### END SOLUTION"

REFUSAL = "this exercise asks you to write it yourself"  # what syndist.grading.forbid says to a refused call
CALLS_THE_PACKAGE = "calls the package"


def refused_by_forbid(description: str) -> bool:
    """Whether a wrong answer takes a library's shortcut ("calls the package: …", "calls kornia: …")."""
    return description.startswith((CALLS_THE_PACKAGE, "calls kornia"))


def load_wrong_answers(path: Path) -> dict[str, dict[int, str]]:
    """The ``WRONG_ANSWERS`` dict of a wrong-answer file (``{}`` when it defines none)."""
    spec = importlib.util.spec_from_file_location(f"wrong_answers_{path.stem}", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return dict(getattr(module, "WRONG_ANSWERS", {}))


def replace_blocks(text: str, replacements: dict[int, str]) -> tuple[str, int]:
    """The solution ``text`` with the numbered solution blocks replaced (marker lines included).

    Args:
        text: a solution file in py:percent format.
        replacements: block number (1 = the first ``### BEGIN SOLUTION`` in the file) to code.

    Returns:
        The new text, and the line number (from 1) of the first replaced block's ``BEGIN`` marker.

    Raises:
        ValueError: a block number that the file does not have, or no replacement at all.
    """
    if not replacements:
        raise ValueError("a wrong answer must replace at least one block")
    lines = text.splitlines()
    out: list[str] = []
    block, inside, replacing, first_line = 0, False, False, None
    for number, line in enumerate(lines, start=1):
        stripped = line.strip()
        if stripped.startswith(BEGIN_SOLUTION):
            block, inside = block + 1, True
            replacing = block in replacements
            if replacing:
                indent = line[: len(line) - len(line.lstrip())]
                code = textwrap.dedent(replacements[block]).strip("\n")
                out += [indent + row if row.strip() else "" for row in code.splitlines()]
                first_line = number if first_line is None else first_line
                continue
        elif stripped.startswith(END_SOLUTION):
            inside = False
            if replacing:
                replacing = False
                continue
        if not (inside and replacing):
            out.append(line)
    unknown = sorted(set(replacements) - set(range(1, block + 1)))
    if unknown:
        raise ValueError(f"blocks {unknown} do not exist: the solution has {block} solution block(s)")
    return "\n".join(out) + "\n", first_line


class Kernels:
    """One kernel at a time, kept for the notebooks of one exercise.

    ``run(key, notebook)`` executes ``notebook`` (its cells get their outputs, as with nbclient) in the kernel
    kept for ``key``, started in a folder of its own (``folder(key)``), after ``%reset -f``; a new key shuts
    the previous kernel down. ``environment``, when given, is the kernels' environment.
    """

    def __init__(self, folder: Callable[[str], Path], environment: dict[str, str] | None = None):
        self.folder, self.environment, self.key, self.client = folder, environment, None, None

    def run(self, key: str, notebook: nbformat.NotebookNode) -> None:
        if key != self.key:
            self.close()
            self.key = key
            self.client = nbclient.NotebookClient(
                notebook, timeout=300, kernel_name="python3",
                resources={"metadata": {"path": str(self.folder(key.replace(" ", "_")))}},
            )
        run = copy.copy(notebook)  # the same cell objects: their outputs land in ``notebook``
        run.cells = [nbformat.v4.new_code_cell("%reset -f"), *notebook.cells]
        self.client.nb = run
        options = {} if self.environment is None else {"env": self.environment}
        self.client.execute(cleanup_kc=False, **options)

    def close(self) -> None:
        if self.client is not None and self.client.kc is not None:
            self.client.kc.stop_channels()
            run_sync(self.client.km.shutdown_kernel)(now=True)
        self.key, self.client = None, None


def failed_cell(notebook: nbformat.NotebookNode) -> int:
    """Index among the code cells of the cell whose output holds the error."""
    code_cells = [c for c in notebook.cells if c.cell_type == "code"]
    return next(i for i, c in enumerate(code_cells) if any(o.get("output_type") == "error" for o in c.outputs))


def code_cell_of_line(text: str, line: int) -> int:
    """Index among the code cells of the cell holding ``line`` (from 1) of a py:percent ``text``."""
    marker = "# %%"
    before = text.splitlines()[: line - 1]
    starts = [row for row in before if row.startswith(marker) and not row.startswith(f"{marker} [markdown]")]
    return len(starts) - 1


def assert_rejected(solution: Path, replacements: dict[int, str], run: Callable[[nbformat.NotebookNode], None],
                    refused: bool = False) -> None:
    """Run ``solution`` with ``replacements`` in place of its blocks (by ``run(notebook)``); it must fail its check.

    With ``refused``, it must fail because the check's ``forbid`` refused a call: the error's message says
    "this exercise asks you to write it yourself".

    Raises:
        AssertionError: the notebook ran through (the check let the answer pass), failed with anything but
            an ``AssertionError`` (a typo, not the check), failed before the replaced block, or, with
            ``refused``, failed without the refusal's message.
    """
    text, first_line = replace_blocks(solution.read_text(encoding="utf-8"), replacements)
    notebook = jupytext.reads(text, fmt="py:percent")
    try:
        run(notebook)
    except nbclient.exceptions.CellExecutionError as error:
        assert error.ename == "AssertionError", f"failed with {error.ename}, not in the check: {error.evalue}"
        replaced = code_cell_of_line(text, first_line)
        assert failed_cell(notebook) >= replaced, "failed before the replaced block ran"
        if refused:
            assert REFUSAL in error.evalue, f"rejected, but not as a call the exercise forbids: {error.evalue}"
    else:
        raise AssertionError(f"{solution.name}: the check lets this wrong answer pass")


@dataclass(frozen=True)
class Case:
    """One notebook run of an exercise: ``kind`` is "solution", "template", "wrong" or "refused" (a wrong
    answer that takes a library's shortcut), ``replacements`` the wrong answer's blocks."""

    solution: Path
    kind: str
    replacements: dict[int, str] | None
    id: str


def exercise_cases() -> list[Case]:
    """Every notebook to run, exercise by exercise: its solution, its template, its wrong answers."""
    cases = []
    for solution in SOLUTIONS:
        cases.append(Case(solution, "solution", None, f"{solution.stem}: solution"))
        cases.append(Case(solution, "template", None, f"{solution.stem}: template"))
        wrong = WRONG_ANSWER_FOLDER / solution.name
        for description, replacements in (load_wrong_answers(wrong) if wrong.is_file() else {}).items():
            kind = "refused" if refused_by_forbid(description) else "wrong"
            cases.append(Case(solution, kind, replacements, f"{solution.stem}: {description}"))
    return cases


def run_case(case: Case, kernels: Kernels) -> None:
    """The solution passes its check; the template and every wrong answer fail it (else AssertionError)."""
    def run(notebook: nbformat.NotebookNode) -> None:
        kernels.run(case.solution.stem, notebook)

    if case.kind == "solution":
        run(jupytext.read(case.solution))
    elif case.kind == "template":
        notebook = jupytext.read(ROOT / "exercises" / case.solution.name)
        try:
            run(notebook)
        except nbclient.exceptions.CellExecutionError as failure:
            # It must fail for the right reason: the learner's missing code, or the check rejecting it; not an
            # import error or a typo in the exercise itself.
            assert failure.ename in {"NotImplementedError", "AssertionError"}, failure
        else:
            raise AssertionError(f"{case.solution.name}: the learner's template passes its check")
        code_cells = [c for c in notebook.cells if c.cell_type == "code"]
        first_todo = next(i for i, c in enumerate(code_cells) if "raise NotImplementedError" in c.source)
        assert failed_cell(notebook) >= first_todo, "the template failed before the learner's first task"
    else:
        assert_rejected(case.solution, case.replacements, run, refused=case.kind == "refused")


class ExerciseRuns:
    """The cases ``cases``, run beside the other tests: a helper thread takes them from the front, a test
    that needs one not yet started takes it out of the queue (:meth:`check`).

    Args:
        cases: the cases the session selected, in the helper's order.
        threads: intra-op threads of the helper's kernels (``OMP_NUM_THREADS``), one by default: the other
            tests hold the other core.
    """

    def __init__(self, cases: list[Case], threads: int = 1):
        self.cases = {case.id: case for case in cases}
        self.pending = [case.id for case in cases]
        self.results: dict[str, BaseException | None] = {}
        self.changed = threading.Condition()
        self.folder = Path(tempfile.mkdtemp(prefix="exercise-runs-"))
        self.environment = {**os.environ, "OMP_NUM_THREADS": str(threads), "MKL_NUM_THREADS": str(threads)}
        self.thread: threading.Thread | None = None
        self.helper_ran, self.seconds = 0, None  # cases the helper ran, and its time from start to end
        self.finished = False  # the helper has stopped taking cases

    def _kernel_folder(self, name: str) -> Path:
        return Path(tempfile.mkdtemp(prefix=f"{name}-", dir=self.folder))

    def start(self) -> None:
        """Start the helper thread (once)."""
        if self.thread is None:
            self.thread = threading.Thread(target=self._work, name="exercise-runs", daemon=True)
            self.thread.start()

    def running(self) -> bool:
        """Whether the helper has started and not yet stopped taking cases (it does not wait)."""
        return self.thread is not None and not self.finished

    def _take(self, wanted: str | None = None) -> Case | None:
        """The next case (``wanted``, or the first when None) out of the queue; None if it is not there."""
        with self.changed:
            if wanted is None:
                return self.cases[self.pending.pop(0)] if self.pending else None
            if wanted not in self.pending:
                return None
            self.pending.remove(wanted)
            return self.cases[wanted]

    def _record(self, case: Case, outcome: BaseException | None) -> None:
        with self.changed:
            self.results[case.id] = outcome
            self.changed.notify_all()

    def _work(self) -> None:
        started, kernels = time.monotonic(), Kernels(self._kernel_folder, self.environment)
        try:
            while (case := self._take()) is not None:
                try:
                    run_case(case, kernels)
                except BaseException as error:  # noqa: BLE001 - the test that asks re-raises it
                    self._record(case, error)
                else:
                    self._record(case, None)
                self.helper_ran += 1
        finally:
            kernels.close()
            self.seconds = time.monotonic() - started
            with self.changed:  # a test waiting for a case the helper never finished stops waiting
                self.finished = True
                self.changed.notify_all()

    def check(self, case: Case, kernels: Kernels) -> None:
        """``run_case(case, …)``: run now in ``kernels`` when the helper has not taken it, else the helper's
        outcome (its exception re-raised here)."""
        if case.id not in self.cases or self._take(case.id) is not None:
            run_case(case, kernels)
            return
        with self.changed:
            self.changed.wait_for(lambda: case.id in self.results or self.finished)
            if case.id not in self.results:
                raise RuntimeError(f"{case.id}: the helper thread ended without running it")
            outcome = self.results[case.id]
        if outcome is not None:
            raise outcome

    def stop(self) -> None:
        """Let the helper finish the case it is running and nothing more, then remove its folders."""
        with self.changed:
            self.pending.clear()
        if self.thread is not None:
            self.thread.join(timeout=600)
        shutil.rmtree(self.folder, ignore_errors=True)


EXERCISE_RUNS = pytest.StashKey[ExerciseRuns]()
"""Where a session keeps its :class:`ExerciseRuns` (``config.stash``)."""
