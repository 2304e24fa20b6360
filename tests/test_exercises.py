"""Every exercise is graded: its solution passes its check, its learner template and its typical wrong answers
fail it.

* The solution (``exercises/solutions/NN_topic.py``) runs as a notebook without an error.
* The learner's template (``exercises/NN_topic.py``) fails: a template that passes its check means a solution
  leaked into it, or a check that cannot fail.
* Each typical wrong answer in ``tests/wrong_answers/NN_topic.py`` fails with an ``AssertionError`` raised by
  the check, at or after the cell it changed: a check that lets the mistake a learner really makes through is
  a check that does not teach. Such a file holds ``WRONG_ANSWERS = {description: {block: code}}``, where
  ``block`` counts the solution's ``### BEGIN SOLUTION`` … ``### END SOLUTION`` blocks from 1 in file order
  and ``code`` replaces that block (dedented, then indented like the block's ``BEGIN`` marker); blocks not
  named keep the solution.
* A wrong answer described as ``"calls the package: …"`` (or ``"calls kornia: …"``) takes the shortcut of
  calling a library function that does the exercise's work; it must be refused by the check's ``forbid``,
  with the message "this exercise asks you to write it yourself", not merely fail a comparison. Every
  exercise has one, except those whose answer the package does not have (``NOTHING_TO_FORBID``).

The notebooks of one exercise run one after another in one kernel, its namespace cleared (``%reset -f``)
before each: every notebook defines all it uses, and a kernel start costs more than most exercises.
"""

from __future__ import annotations

import copy
import importlib.util
import textwrap
from collections.abc import Callable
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
# Exercises whose answer no function of the package computes: nothing for their checks to forbid.
NOTHING_TO_FORBID = {
    "00_introduction": "depth from distance and angle is one product; the package has no function for it",
    "10_ablations": "a new AblationRow is built with the package by design, and no function pairs runs by seed",
}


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
    kept for ``key``, started in a folder of its own, after ``%reset -f``; a new key shuts the previous
    kernel down.
    """

    def __init__(self, folders: pytest.TempPathFactory):
        self.folders, self.key, self.client = folders, None, None

    def run(self, key: str, notebook: nbformat.NotebookNode) -> None:
        if key != self.key:
            self.close()
            folder = self.folders.mktemp(key.replace(" ", "_"))
            self.key = key
            self.client = nbclient.NotebookClient(
                notebook, timeout=300, kernel_name="python3", resources={"metadata": {"path": str(folder)}}
            )
        run = copy.copy(notebook)  # the same cell objects: their outputs land in ``notebook``
        run.cells = [nbformat.v4.new_code_cell("%reset -f"), *notebook.cells]
        self.client.nb = run
        self.client.execute(cleanup_kc=False)

    def close(self) -> None:
        if self.client is not None and self.client.kc is not None:
            self.client.kc.stop_channels()
            run_sync(self.client.km.shutdown_kernel)(now=True)
        self.key, self.client = None, None


@pytest.fixture(scope="module")
def kernels(tmp_path_factory: pytest.TempPathFactory):
    pool = Kernels(tmp_path_factory)
    yield pool
    pool.close()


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


def _cases() -> list:
    """Every notebook to run, exercise by exercise: its solution, its template, its wrong answers."""
    cases = []
    for solution in SOLUTIONS:
        cases.append(pytest.param(solution, "solution", None, id=f"{solution.stem}: solution"))
        cases.append(pytest.param(solution, "template", None, id=f"{solution.stem}: template"))
        wrong = WRONG_ANSWER_FOLDER / solution.name
        for description, replacements in (load_wrong_answers(wrong) if wrong.is_file() else {}).items():
            kind = "refused" if refused_by_forbid(description) else "wrong"
            cases.append(pytest.param(solution, kind, replacements, id=f"{solution.stem}: {description}"))
    return cases


def test_every_solution_has_a_template():
    assert SOLUTIONS and {p.name for p in SOLUTIONS} == {p.name for p in TEMPLATES}


@pytest.mark.parametrize("solution", SOLUTIONS, ids=[p.stem for p in SOLUTIONS])
def test_every_exercise_has_wrong_answers(solution: Path):
    path = WRONG_ANSWER_FOLDER / solution.name
    assert path.is_file(), f"{solution.name}: no typical wrong answers in {path.relative_to(ROOT)}"
    answers = load_wrong_answers(path)
    assert answers, f"{path.relative_to(ROOT)} defines no WRONG_ANSWERS"
    for description, replacements in answers.items():
        replace_blocks(solution.read_text(encoding="utf-8"), replacements)  # every block it names exists
        assert description.strip(), "a wrong answer needs a description"
    shortcuts = [d for d in answers if d.startswith(CALLS_THE_PACKAGE)]
    forbids = "forbid(" in solution.read_text(encoding="utf-8")
    if solution.stem in NOTHING_TO_FORBID:
        assert not forbids and not shortcuts, f"{solution.stem} has something to forbid: not NOTHING_TO_FORBID"
    else:
        assert shortcuts, f"{path.relative_to(ROOT)}: no wrong answer that {CALLS_THE_PACKAGE} (to be refused)"
        assert forbids, f"{solution.name}: its check forbids nothing, so it cannot refuse the package's answer"


def test_every_wrong_answer_file_has_an_exercise():
    orphans = [p.name for p in WRONG_ANSWER_FOLDER.glob("[0-9][0-9]_*.py") if p.name not in {s.name for s in SOLUTIONS}]
    assert not orphans, f"wrong answers for exercises that do not exist: {orphans}"


@pytest.mark.parametrize(("solution", "kind", "replacements"), _cases())
def test_exercise(solution: Path, kind: str, replacements: dict[int, str] | None, kernels: Kernels):
    """The solution passes its check; the template and every wrong answer fail it."""
    def run(notebook: nbformat.NotebookNode) -> None:
        kernels.run(solution.stem, notebook)

    if kind == "solution":
        run(jupytext.read(solution))
    elif kind == "template":
        template = ROOT / "exercises" / solution.name
        notebook = jupytext.read(template)
        with pytest.raises(nbclient.exceptions.CellExecutionError) as failure:
            run(notebook)
        # It must fail for the right reason: the learner's missing code, or the check rejecting it; not an
        # import error or a typo in the exercise itself.
        assert failure.value.ename in {"NotImplementedError", "AssertionError"}, failure.value
        code_cells = [c for c in notebook.cells if c.cell_type == "code"]
        first_todo = next(i for i, c in enumerate(code_cells) if "raise NotImplementedError" in c.source)
        assert failed_cell(notebook) >= first_todo, "the template failed before the learner's first task"
    else:
        assert_rejected(solution, replacements, run, refused=kind == "refused")


# The machinery itself, on a toy exercise: a check that cannot fail must be caught.

TOY = '''# %% [markdown]
# # Toy · double a number

# %%
def double(x):
    ### BEGIN SOLUTION
    return 2 * x
    ### END SOLUTION


### BEGIN SOLUTION
answer = 42
### END SOLUTION

# %%
from syndist.grading import check

check(double(3) == 6, "double(3)")
check(double(0) == 0, "double(0)")
'''


@pytest.fixture
def toy(tmp_path: Path) -> Path:
    path = tmp_path / "00_toy.py"
    path.write_text(TOY, encoding="utf-8")
    return path


def test_replace_blocks_indents_and_keeps_the_rest(toy: Path):
    text, first_line = replace_blocks(toy.read_text(), {1: "if x:\n    return x\nreturn 0\n"})
    assert "    if x:\n        return x\n    return 0\n" in text
    assert "answer = 42" in text and text.count(BEGIN_SOLUTION) == 1
    assert TOY.splitlines()[first_line - 1].strip() == BEGIN_SOLUTION
    with pytest.raises(ValueError, match="do not exist"):
        replace_blocks(toy.read_text(), {3: "pass"})
    with pytest.raises(ValueError, match="at least one"):
        replace_blocks(toy.read_text(), {})


@pytest.fixture
def run_toy(kernels: Kernels) -> Callable[[nbformat.NotebookNode], None]:
    return lambda notebook: kernels.run("toy", notebook)


def test_machinery_accepts_a_rejected_answer(toy: Path, run_toy):
    assert_rejected(toy, {1: "return x + x * x"}, run_toy)  # 3 + 9 ≠ 6: the check rejects it


def test_machinery_fails_on_an_answer_the_check_lets_pass(toy: Path, run_toy):
    # x + x equals 2x: "wrong" in name only, and the check, rightly, lets it pass; so must the test fail.
    with pytest.raises(AssertionError, match="lets this wrong answer pass"):
        assert_rejected(toy, {1: "return x + x"}, run_toy)
    # A check that tests only 0 and 3 misses x * x - x (0 → 0, 3 → 6): the test must fail too.
    with pytest.raises(AssertionError, match="lets this wrong answer pass"):
        assert_rejected(toy, {1: "return x * x - x"}, run_toy)


def test_machinery_fails_on_an_error_that_is_not_the_check(toy: Path, run_toy):
    with pytest.raises(AssertionError, match="SyntaxError|IndentationError"):
        assert_rejected(toy, {1: "return 2 *"}, run_toy)
    with pytest.raises(AssertionError, match="NameError"):
        assert_rejected(toy, {1: "return undefined_name"}, run_toy)


def test_machinery_fails_when_the_notebook_breaks_before_the_block(tmp_path: Path, run_toy):
    toy = tmp_path / "00_toy.py"
    toy.write_text("# %%\nassert False, 'broken set-up'\n\n" + TOY, encoding="utf-8")
    with pytest.raises(AssertionError, match="before the replaced block"):
        assert_rejected(toy, {1: "return 3 * x"}, run_toy)


TOY_FORBID = '''# %% [markdown]
# # Toy · invert a pose by hand

# %%
import torch


def invert(T):
    ### BEGIN SOLUTION
    R, t = T[:, :3, :3], T[:, :3, 3:]
    out = torch.eye(4).repeat(T.shape[0], 1, 1)
    out[:, :3, :3], out[:, :3, 3:] = R.transpose(1, 2), -R.transpose(1, 2) @ t
    return out
    ### END SOLUTION


# %%
from syndist.grading import compare, forbid

T = torch.eye(4)[None]
T[0, :3, 3] = torch.tensor([1.0, 2.0, 3.0])
with forbid("syndist.geometry.invert_pose"):
    got = invert(T)
compare("translation of the inverse", got[0, :3, 3], [-1.0, -2.0, -3.0], atol=1e-6, rtol=0)
'''


@pytest.fixture
def toy_forbid(tmp_path: Path) -> Path:
    path = tmp_path / "00_toy_forbid.py"
    path.write_text(TOY_FORBID, encoding="utf-8")
    return path


def test_machinery_refuses_a_call_to_the_package(toy_forbid: Path, run_toy):
    run_toy(jupytext.read(toy_forbid))  # the solution passes, inside forbid
    shortcut = "from syndist.geometry import invert_pose\n\nreturn invert_pose(T)\n"
    assert_rejected(toy_forbid, {1: shortcut}, run_toy, refused=True)
    # The same shortcut through a name imported before the check: still refused.
    aliased = TOY_FORBID.replace("import torch\n", "import torch\n\nfrom syndist.geometry import invert_pose as inv\n")
    toy_forbid.write_text(aliased, encoding="utf-8")
    assert_rejected(toy_forbid, {1: "return inv(T)\n"}, run_toy, refused=True)


def test_machinery_fails_on_a_refusal_for_another_reason(toy_forbid: Path, run_toy):
    # A plainly wrong inverse is rejected by the comparison, not refused: "refused" must not accept it.
    with pytest.raises(AssertionError, match="not as a call the exercise forbids"):
        assert_rejected(toy_forbid, {1: "return T.clone()\n"}, run_toy, refused=True)


def test_kernel_forgets_the_previous_notebook(toy: Path, run_toy):
    run_toy(jupytext.read(toy))  # defines double and answer
    leftover = jupytext.reads("# %%\nanswer\n", fmt="py:percent")
    with pytest.raises(nbclient.exceptions.CellExecutionError) as failure:
        run_toy(leftover)
    assert failure.value.ename == "NameError"
