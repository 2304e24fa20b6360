"""The book builds from the chapters, failing on any failing cell, and every chapter page shows figures.

The build (the `book_html` fixture in tests/conftest.py) executes every chapter as `make book` does, once
per session: tests/test_browser.py reads the same build. It is the one run of the chapters in `make test`,
so it must fail on a failing cell and say which (tests/book_build.py).
"""

from __future__ import annotations

import ast
import re
from pathlib import Path

import pytest
import yaml
from book_build import BackgroundBuild, _environment, build_book, failure_message

from syndist.literate import chapter_files, read_chapter_file

ROOT = Path(__file__).resolve().parents[1]


def toc_files() -> list[str]:
    text = (ROOT / "_toc.yml").read_text()
    return re.findall(r"^\s*(?:root|- file):\s*(\S+)", text, flags=re.MULTILINE)


def test_every_chapter_is_in_the_toc():
    chapters = {f"book/{p.stem}" for p in chapter_files(ROOT)}
    assert chapters == set(toc_files())


def test_the_build_executes_every_chapter_and_stops_at_a_failing_cell():
    """The book build is what runs the chapters' check cells in `make test`: it must execute every page on
    every build (no cache that skips a chapter) and fail on an error (the default only warns)."""
    execute = yaml.safe_load((ROOT / "_config.yml").read_text(encoding="utf-8"))["execute"]
    assert execute["execute_notebooks"] == "force"
    assert execute["raise_on_error"] is True and execute["allow_errors"] is False


TOY_CHAPTERS = {
    "00_intro.py": "# %% [markdown]\n# # Intro\n\n# %%\nprint('hello')\n",
    "01_bad.py": ("# %% [markdown]\n# # Bad\n\n# %%\nx = 1\n\n# %%\n#| hide\nfrom syndist.grading import check\n"
                  "check(x == 2, 'x is two')\n\n# %%\nprint('never run')\n"),
}


def toy_book(root: Path) -> Path:
    """A two-page book under `root` read and executed with the book's own settings (`_config.yml`'s
    `execute` and reader); its second chapter's cell 3 (line 7) fails a check."""
    config = yaml.safe_load((ROOT / "_config.yml").read_text(encoding="utf-8"))
    sphinx = {k: config["sphinx"]["config"][k] for k in ("nb_custom_formats", "nb_execution_show_tb")}
    toy = {"title": "toy", "only_build_toc_files": True, "execute": config["execute"], "sphinx": {"config": sphinx}}
    (root / "_config.yml").write_text(yaml.safe_dump(toy), encoding="utf-8")
    (root / "_toc.yml").write_text("format: jb-book\nroot: book/00_intro\nchapters:\n  - file: book/01_bad\n")
    (root / "book").mkdir()
    for name, text in TOY_CHAPTERS.items():
        (root / "book" / name).write_text(text, encoding="utf-8")
    return root


# What jupyter-book 1.0 prints when a cell fails (colours and most of Sphinx's traceback left out).
FAILED_BUILD = """\
\x1b[91mException occurred:\x1b[39;49;00m
myst_nb.core.execute.base.ExecutionError: {chapter}
Traceback (most recent call last):
  File "nbclient/client.py", line 918, in _check_raise_for_error
    raise CellExecutionError.from_cell_and_msg(cell, exec_reply_content)
nbclient.exceptions.CellExecutionError: An error occurred while executing the following cell:
------------------
from syndist.grading import check
check(x == 2, 'x is two')
------------------


\x1b[31m---------------------------------------------------------------------------\x1b[39m
\x1b[31mAssertionError\x1b[39m                            Traceback (most recent call last)
Cell In[2], line 2
      1 from syndist.grading import check
----> 2 check(x == 2, 'x is two')

\x1b[31mAssertionError\x1b[39m: ✗ x is two


The above exception was the direct cause of the following exception:

Traceback (most recent call last):
myst_nb.core.execute.base.ExecutionError: {chapter}
RuntimeError: There was an error in building your book. Look above for the cause.
"""


def test_a_failed_build_names_the_chapter_and_the_cell(tmp_path):
    root = toy_book(tmp_path)
    message = failure_message(FAILED_BUILD.format(chapter=root / "book" / "01_bad.py"), root)
    assert message.startswith("book/01_bad.py, cell 3 (line 7) fails: AssertionError: ✗ x is two\n"), message
    assert "check(x == 2, 'x is two')" in message and "\x1b" not in message
    timed_out = (f"myst_nb.core.execute.base.ExecutionError: {root / 'book' / '01_bad.py'}\nTraceback:\n"
                 "nbclient.exceptions.CellTimeoutError: A cell timed out while it was being executed, after 600 s.\n")
    assert failure_message(timed_out, root) == ("book/01_bad.py does not execute: nbclient.exceptions."
                                                "CellTimeoutError: A cell timed out while it was being executed, "
                                                "after 600 s.")
    assert failure_message("Extension error: no such extension", root).startswith("the book does not build:\n")


@pytest.mark.slow  # ten seconds or more: two kernels, twice
@pytest.mark.parametrize("how", ["in the foreground", "in the background"])
def test_a_failing_cell_fails_the_build_naming_its_chapter_and_cell(tmp_path, how):
    root = toy_book(tmp_path)
    if how == "in the foreground":
        result = build_book(root, timeout=600)
    else:  # as make test builds the book: beside the other tests, its output in a file
        build = BackgroundBuild(root, tmp_path / "build.log", timeout=600)
        result = build.wait()
        assert not build.running() and build.seconds > 0
    assert result.returncode != 0, "a failing check cell did not fail the build"
    message = failure_message(result.stdout + result.stderr, root)
    assert message.startswith("book/01_bad.py, cell 3 (line 7) fails: AssertionError: ✗ x is two\n"), message


@pytest.mark.slow  # a few seconds: one kernel
def test_a_background_build_runs_its_kernels_on_one_thread(tmp_path, monkeypatch):
    """Beside the other tests each kernel gets one intra-op thread, whatever the session's environment."""
    monkeypatch.setenv("OMP_NUM_THREADS", "2")
    root = toy_book(tmp_path)
    (root / "book" / "01_bad.py").write_text(
        "# %% [markdown]\n# # Threads\n\n# %%\nimport os\n\nimport torch\n\nfrom syndist.grading import check\n"
        "check(torch.get_num_threads() == 1 and os.environ['OMP_NUM_THREADS'] == '1', 'one thread')\n",
        encoding="utf-8")
    result = BackgroundBuild(root, tmp_path / "build.log", timeout=600).wait()
    assert result.returncode == 0, failure_message(result.stdout, root)
    assert _environment()["OMP_NUM_THREADS"] == "2" and _environment(1)["MKL_NUM_THREADS"] == "1"


def test_a_background_build_past_its_time_is_stopped_and_fails(tmp_path):
    build = BackgroundBuild(toy_book(tmp_path), tmp_path / "build.log", timeout=0.5)
    result = build.wait()
    assert build.process.poll() is not None, "the build still runs after its time"
    assert result.returncode != 0
    assert result.stdout.endswith("RuntimeError: the book build did not finish in 0.5 s\n"), result.stdout[-300:]
    assert failure_message(result.stdout, tmp_path).startswith("the book does not build:\n")


@pytest.mark.slow
def test_book_builds_and_shows_figures(book_html: Path):
    for page in toc_files():
        text = (book_html / f"{page}.html").read_text(encoding="utf-8")
        assert "#| export" not in text, f"{page}: a directive line was rendered"
        assert re.search(r'<img[^>]+src="[^"]*_images/', text), f"{page}: no figure rendered"
        assert "Traceback" not in text, f"{page}: an error is shown on the page"


def bare_asserts(path: Path) -> list[int]:
    """Line numbers of `assert` statements in the teaching (unexported) code cells of a chapter."""
    lines = path.read_text(encoding="utf-8").splitlines()
    found = []
    for cell in read_chapter_file(path).cells:
        if cell.kind != "code" or any(name == "export" for name, _ in cell.directives):
            continue
        # IPython's % and ! lines are not Python; blank them so that the cell parses and lines keep their numbers.
        source = "\n".join("" if ln.lstrip().startswith(("%", "!")) else ln for ln in cell.source.splitlines())
        for node in ast.walk(ast.parse(source)):
            if isinstance(node, ast.Assert):
                first = cell.source.splitlines()[node.lineno - 1].strip()
                found.append(next(i for i in range(cell.line, len(lines) + 1) if lines[i - 1].strip() == first))
    return sorted(found)


@pytest.mark.parametrize("chapter", [f"book/{p.name}" for p in chapter_files(ROOT)])
def test_check_cells_use_grading(chapter: str):
    """A chapter's checks are `syndist.grading`'s `check`/`compare`, one style (a bare `assert` says nothing
    when it passes, and is skipped under `python -O`)."""
    found = bare_asserts(ROOT / chapter)
    assert not found, f"{chapter}: bare assert at line(s) {found}: use syndist.grading.check or compare"
