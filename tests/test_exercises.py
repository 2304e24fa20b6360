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
before each: every notebook defines all it uses, and a kernel start costs more than most exercises. A session
runs them beside its other tests (tests/exercise_runs.py): each case here re-raises the outcome of its run,
wherever it ran.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import jupytext
import nbclient
import nbformat
import pytest
from exercise_runs import (
    BEGIN_SOLUTION,
    CALLS_THE_PACKAGE,
    EXERCISE_RUNS,
    ROOT,
    SOLUTIONS,
    TEMPLATES,
    WRONG_ANSWER_FOLDER,
    Case,
    ExerciseRuns,
    Kernels,
    assert_rejected,
    exercise_cases,
    load_wrong_answers,
    replace_blocks,
    run_case,
)

# Exercises whose answer no function of the package computes: nothing for their checks to forbid.
NOTHING_TO_FORBID = {
    "00_introduction": "depth from distance and angle is one product; the package has no function for it",
    "10_ablations": "a new AblationRow is built with the package by design, and no function pairs runs by seed",
}


@pytest.fixture(scope="module")
def kernels(tmp_path_factory: pytest.TempPathFactory):
    pool = Kernels(tmp_path_factory.mktemp)
    yield pool
    pool.close()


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


CASES = exercise_cases()


@pytest.mark.parametrize("case", CASES, ids=[case.id for case in CASES])
def test_exercise(case: Case, kernels: Kernels, request: pytest.FixtureRequest):
    """The solution passes its check; the template and every wrong answer fail it (``run_case``), run here or
    by the session's helper beside the other tests (tests/exercise_runs.py)."""
    runs = request.config.stash.get(EXERCISE_RUNS, None)
    if runs is None:
        run_case(case, kernels)
    else:
        runs.check(case, kernels)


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


def _toy_cases(toy: Path) -> list[Case]:
    return [Case(toy, "wrong", {1: "return x + x * x"}, "toy: rejected"),
            Case(toy, "wrong", {1: "return x + x"}, "toy: let through"),
            Case(toy, "solution", None, "toy: solution")]


def _check_toy_verdicts(runs: ExerciseRuns, cases: list[Case], kernels: Kernels) -> None:
    runs.check(cases[0], kernels)  # the check rejects it: no error
    with pytest.raises(AssertionError, match="lets this wrong answer pass"):
        runs.check(cases[1], kernels)
    runs.check(cases[2], kernels)


def test_helper_runs_the_cases_and_reraises_their_failures(toy: Path, kernels: Kernels):
    cases = _toy_cases(toy)
    runs = ExerciseRuns(cases)
    try:
        runs.start()
        runs.thread.join(timeout=300)
        assert runs.helper_ran == len(cases) and not runs.pending
        _check_toy_verdicts(runs, cases, kernels)  # each outcome the helper's, re-raised here
    finally:
        runs.stop()


def test_a_case_the_helper_has_not_started_runs_in_the_test(toy: Path, kernels: Kernels):
    cases = _toy_cases(toy)
    runs = ExerciseRuns(cases)  # never started: every case is taken out of the queue and run here
    try:
        _check_toy_verdicts(runs, cases, kernels)
        assert runs.helper_ran == 0 and not runs.pending and not runs.results
    finally:
        runs.stop()


def test_the_session_hands_every_selected_case_to_the_helper(request: pytest.FixtureRequest):
    """Each exercise case this session selected is in its helper's queue, by the cases' own ids (pytest
    escapes the non-ASCII characters of its test ids, which some cases' ids have, so the two must not be
    mixed)."""
    runs = request.config.stash.get(EXERCISE_RUNS, None)
    selected = [item.callspec.params["case"].id for item in request.session.items
                if getattr(item, "originalname", None) == "test_exercise"]
    if not selected:
        pytest.skip("this session runs no exercise case")
    assert runs is not None, "exercise cases selected, but the session started no ExerciseRuns"
    assert set(selected) == set(runs.cases), sorted(set(selected) ^ set(runs.cases))[:5]
    assert any(not case_id.isascii() for case_id in selected)  # so the check above covers such ids


def test_a_case_the_helper_took_but_never_finished_is_an_error_not_a_wait(toy: Path, kernels: Kernels):
    runs = ExerciseRuns(_toy_cases(toy))
    try:
        taken = runs._take()  # as a helper that then stopped (a crash outside run_case)
        runs.pending.clear()
        runs.start()  # a helper with nothing left to take: it ends at once
        runs.thread.join(timeout=60)
        with pytest.raises(RuntimeError, match="^toy: rejected: the helper thread ended without running it$"):
            runs.check(taken, kernels)
    finally:
        runs.stop()
