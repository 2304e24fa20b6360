"""The book builds from the chapters, failing on any failing cell, and every chapter page shows figures.

This executes every chapter (as `make book` does) into a temporary folder.
"""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import pytest

from syndist.literate import chapter_files

ROOT = Path(__file__).resolve().parents[1]


def toc_files() -> list[str]:
    text = (ROOT / "_toc.yml").read_text()
    return re.findall(r"^\s*(?:root|- file):\s*(\S+)", text, flags=re.MULTILINE)


def test_every_chapter_is_in_the_toc():
    chapters = {f"book/{p.stem}" for p in chapter_files(ROOT)}
    assert chapters == set(toc_files())


@pytest.mark.slow
def test_book_builds_and_shows_figures(tmp_path: Path):
    jupyter_book = Path(sys.executable).with_name("jupyter-book")
    result = subprocess.run(
        [str(jupyter_book), "build", "--all", str(ROOT), "--path-output", str(tmp_path)],
        capture_output=True, text=True, timeout=1800,
    )
    assert result.returncode == 0, result.stdout[-4000:] + result.stderr[-4000:]
    html = tmp_path / "_build" / "html"
    for page in toc_files():
        text = (html / f"{page}.html").read_text(encoding="utf-8")
        assert "#| export" not in text, f"{page}: a directive line was rendered"
        assert re.search(r'<img[^>]+src="[^"]*_images/', text), f"{page}: no figure rendered"
        assert "Traceback" not in text, f"{page}: an error is shown on the page"
