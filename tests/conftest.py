"""Shared test fixtures."""

from __future__ import annotations

import os
import shutil
from pathlib import Path

import pytest
import torch
from book_build import build_book, failure_message

ROOT = Path(__file__).resolve().parents[1]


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
def book_html() -> Path:
    """The rendered book, built once per test session and shared by every test that reads it.

    The build executes every chapter (what `make book` does, into the same `_build/html`), failing on the
    first failing cell: it is the one run of the chapters in `make test`, and its failure names the chapter
    and the cell (tests/book_build.py). It takes minutes, so tests/test_book.py and tests/test_browser.py
    read one build. `SYNDIST_BOOK_HTML=path/to/html` reads a book built beforehand instead (to rerun the page
    checks without executing the chapters again).

    Returns:
        The folder holding `index.html`.
    """
    prebuilt = os.environ.get("SYNDIST_BOOK_HTML")
    if prebuilt:
        html = Path(prebuilt).resolve()
        assert (html / "index.html").is_file(), f"SYNDIST_BOOK_HTML={prebuilt}: no index.html there"
        return html
    result = build_book(ROOT)
    if result.returncode != 0:
        pytest.fail(failure_message(result.stdout + result.stderr, ROOT), pytrace=False)
    return ROOT / "_build" / "html"
