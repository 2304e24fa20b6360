"""The book builds from the chapters, failing on any failing cell, and every chapter page shows figures.

The build (the `book_html` fixture in tests/conftest.py) executes every chapter as `make book` does, once
per session: tests/test_browser.py reads the same build.
"""

from __future__ import annotations

import ast
import re
from pathlib import Path

import pytest

from syndist.literate import chapter_files, read_chapter_file

ROOT = Path(__file__).resolve().parents[1]


def toc_files() -> list[str]:
    text = (ROOT / "_toc.yml").read_text()
    return re.findall(r"^\s*(?:root|- file):\s*(\S+)", text, flags=re.MULTILINE)


def test_every_chapter_is_in_the_toc():
    chapters = {f"book/{p.stem}" for p in chapter_files(ROOT)}
    assert chapters == set(toc_files())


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
