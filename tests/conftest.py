"""Shared test fixtures."""

from __future__ import annotations

import os
import shutil
from pathlib import Path

import pytest
import torch
from book_build import BackgroundBuild, build_book, failure_message
from browser_pages import BACKGROUND_RENDER, BackgroundRender, find_browser
from exercise_runs import EXERCISE_RUNS, ExerciseRuns

ROOT = Path(__file__).resolve().parents[1]
BOOK_LOG = ROOT / "_build" / "book_build.log"
_BOOK = pytest.StashKey[BackgroundBuild]()
_THREADS = pytest.StashKey[int]()
_RENDER_WANTED = pytest.StashKey[bool]()


def _reads_the_book(item: pytest.Item) -> bool:
    return "book_html" in getattr(item, "fixturenames", ())


def _runs_an_exercise(item: pytest.Item) -> bool:
    return getattr(item, "originalname", None) == "test_exercise" and item.module.__name__.endswith("test_exercises")


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    """The tests that read the built book go last, so that the build (started when collection ends) runs
    beside every other test, and the exercises' notebook runs just before them, last to first: the helper
    that runs them beside the other tests (tests/exercise_runs.py) starts from the first, so the two meet in
    the middle. The other groups keep their order."""
    book = [i for i in items if _reads_the_book(i)]
    exercises = [i for i in items if _runs_an_exercise(i)]
    rest = [i for i in items if not _reads_the_book(i) and not _runs_an_exercise(i)]
    items[:] = rest + exercises[::-1] + book


def pytest_collection_finish(session: pytest.Session) -> None:
    """Start the book build in the background when a selected test reads it (`make test`; not `make unit`,
    not `SYNDIST_BOOK_HTML`, not `--collect-only`)."""
    if os.environ.get("SYNDIST_BOOK_HTML") or session.config.option.collectonly:
        return
    if any(_reads_the_book(item) for item in session.items):
        session.config.stash[_BOOK] = BackgroundBuild(ROOT, BOOK_LOG)
        session.config.stash[_RENDER_WANTED] = any("rendered" in getattr(i, "fixturenames", ()) for i in session.items)
    # the selected cases, in the order opposite to the tests' (pytest_collection_modifyitems)
    cases = [item.callspec.params["case"] for item in reversed(session.items) if _runs_an_exercise(item)]
    if cases:
        runs = ExerciseRuns(cases)
        session.config.stash[EXERCISE_RUNS] = runs
        if _BOOK not in session.config.stash:
            runs.start()  # `make unit`: the second core is free now; `make test`: once the book is done


def _start_rendering(config: pytest.Config) -> None:
    """Once the build has succeeded, render the pages for tests/test_browser.py in one Chromium on the core
    the build leaves free, while the other tests still run (a session without those tests, or without
    Chromium, renders nothing)."""
    if not config.stash.get(_RENDER_WANTED, False):
        return
    config.stash[_RENDER_WANTED] = False  # decided once, when the build has ended
    browser = find_browser()
    if browser is not None and config.stash[_BOOK].process.returncode == 0:
        config.stash[BACKGROUND_RENDER] = BackgroundRender(browser, ROOT / "_build" / "html", browsers=1)


def _background_running(config: pytest.Config) -> bool:
    """Whether the book build, the pages' rendering or the exercises' helper holds the other core now; the
    rendering starts when the build has ended, the exercises when both have."""
    build = config.stash.get(_BOOK, None)
    if build is not None and build.running():
        return True
    if build is not None:
        _start_rendering(config)
    render = config.stash.get(BACKGROUND_RENDER, None)
    if render is not None and render.running():
        return True
    runs = config.stash.get(EXERCISE_RUNS, None)
    if runs is None:
        return False
    runs.start()
    return runs.running()


def pytest_runtest_setup(item: pytest.Item) -> None:
    """While the book builds, while its pages render and while the exercises' helper runs notebooks, the
    tests run on one intra-op thread: that work holds the other core, and two processes spinning two threads
    each on two cores make every operator wait for the scheduler. The count the session had comes back once
    all are done."""
    if _background_running(item.config):
        if _THREADS not in item.config.stash:
            item.config.stash[_THREADS] = torch.get_num_threads()
        torch.set_num_threads(1)
    elif _THREADS in item.config.stash:
        torch.set_num_threads(item.config.stash[_THREADS])
        del item.config.stash[_THREADS]


def pytest_terminal_summary(terminalreporter, config: pytest.Config) -> None:
    build = config.stash.get(_BOOK, None)
    if build is not None and build.seconds is not None:
        terminalreporter.write_line(f"book build: {build.seconds:.0f} s, beside the other tests ({BOOK_LOG})")
    render = config.stash.get(BACKGROUND_RENDER, None)
    if render is not None and render.seconds is not None:
        terminalreporter.write_line(f"book pages in Chromium: {render.seconds:.0f} s, beside the other tests")
    runs = config.stash.get(EXERCISE_RUNS, None)
    if runs is not None and runs.seconds is not None:
        terminalreporter.write_line(f"exercises: {runs.helper_ran} of {len(runs.cases)} notebook runs in "
                                    f"{runs.seconds:.0f} s beside the other tests, the rest in the tests")


def pytest_unconfigure(config: pytest.Config) -> None:
    build = config.stash.get(_BOOK, None)
    if build is not None:
        build.stop()
    render = config.stash.get(BACKGROUND_RENDER, None)
    if render is not None:  # a session that ends early: let its browser close
        render.wait(timeout=120)
    runs = config.stash.get(EXERCISE_RUNS, None)
    if runs is not None:
        runs.stop()


@pytest.fixture(scope="module")
def one_thread():
    """Run a module's tests on one intra-op thread.

    Their tensors are small: when every core is busy, a second thread makes every operator wait for a
    scheduler time slice (an `exp` on a few thousand numbers goes from microseconds to milliseconds).
    """
    previous = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(previous)


@pytest.fixture(scope="module")
def module_tmp(tmp_path_factory, request) -> Path:
    """A folder for a test module's shared fixtures (rendered drives, training runs), removed as soon as the
    module's tests are done: a run's checkpoint of SynDistNet with its Adam moments is about 300 MB, and
    pytest's own folders would keep every module's until the session ends."""
    path = tmp_path_factory.mktemp(request.module.__name__.rsplit(".", 1)[-1])
    yield path
    shutil.rmtree(path, ignore_errors=True)


@pytest.fixture(scope="session")
def book_html(request: pytest.FixtureRequest) -> Path:
    """The rendered book, built once per test session and shared by every test that reads it.

    The build executes every chapter (what `make book` does, into the same `_build/html`), failing on the
    first failing cell: it is the one run of the chapters in `make test`, and its failure names the chapter
    and the cell (tests/book_build.py). It takes minutes, so tests/test_book.py and tests/test_browser.py
    read one build, which starts in the background as soon as the session knows its tests
    (`pytest_collection_finish`) and runs beside the others; those that read it run last.
    `SYNDIST_BOOK_HTML=path/to/html` reads a book built beforehand instead (to rerun the page checks without
    executing the chapters again).

    Returns:
        The folder holding `index.html`.
    """
    prebuilt = os.environ.get("SYNDIST_BOOK_HTML")
    if prebuilt:
        html = Path(prebuilt).resolve()
        assert (html / "index.html").is_file(), f"SYNDIST_BOOK_HTML={prebuilt}: no index.html there"
        return html
    build = request.config.stash.get(_BOOK, None)
    result = build.wait() if build is not None else build_book(ROOT)
    if result.returncode != 0:
        pytest.fail(failure_message(result.stdout + result.stderr, ROOT), pytrace=False)
    return ROOT / "_build" / "html"
