"""The book as a reader sees it: every page opened in headless Chromium with the network unplugged.

Headless Chromium, driven over the DevTools protocol (tests/browser_pages.py; each page alone in its tab),
loads each page of `_toc.yml` from `file://` with every connection refused (a dead proxy, and no host name
resolves), waits for its images and for MathJax, then reads the DOM and measures the laid-out page. On every
page: every formula is typeset by the bundled MathJax (no raw `\\(`, `\\[` or TeX command left in the text, no
MathJax error, no TeX printed as text, no display wider than the text column); every `<img>`, script and
stylesheet resolves to a file of the build, the browser can show every image and nothing is asked of the
network; no traceback, error output or uncaught script error is shown. Across the book: every page is
reachable from `index.html` by links, and the appendices form the last part. A screenshot of each page (its
top 8,000 pixels, at half scale) goes to `_build/screenshots/` for a person to look at.

The book is built once per test run (the `book_html` fixture of tests/conftest.py), and its pages are rendered
once: in one Chromium beside the tests still running when the build ends, or else by the `rendered` fixture,
in one Chromium per core (two at most). Without Chromium (Debian: `apt-get install chromium`) the page checks
are skipped, except under `CI=true`, where a missing browser fails.
"""

from __future__ import annotations

import os
import re
from pathlib import Path
from urllib.parse import unquote, urlsplit

import pytest
from browser_pages import (
    BACKGROUND_RENDER,
    PAGES,
    ROOT,
    WINDOW,
    BackgroundRender,
    RenderedPage,
    find_browser,
    render_all,
    render_pages,
    toc,
)
from bs4 import BeautifulSoup, SoupStrainer

TEX_COMMAND = re.compile(
    r"\\(?:frac|theta|alpha|rho|mathbf|mathrm|begin|end|sum|sqrt|text|operatorname|hat|left|right)\b"
)


@pytest.fixture(scope="module")
def browser() -> str:
    path = find_browser()
    if path is None:
        reason = "no Chromium found (Debian: apt-get install chromium), so the book is not checked in a browser"
        if os.environ.get("CI") == "true":
            pytest.fail(f"{reason}; CI must run this test (.ci/run installs Chromium)", pytrace=False)
        pytest.skip(reason)
    return path


@pytest.fixture(scope="module")
def rendered(request: pytest.FixtureRequest, browser: str, book_html: Path) -> dict[str, RenderedPage]:
    """Every toc page rendered once, keyed by its toc name (`book/01_fisheye_geometry`): the rendering the
    session started when the book was built (tests/conftest.py), or now, in one Chromium per core (two at
    most: MathJax typesets a page on one thread)."""
    started = request.config.stash.get(BACKGROUND_RENDER, None)
    if started is not None and started.book_html == book_html.resolve():
        return started.result()
    return render_all(browser, book_html, browsers=min(2, os.cpu_count() or 1))


NOT_READ = frozenset({"script", "style", "pre", "code", "mjx-container", "textarea", "svg"})


def reader_text(dom: BeautifulSoup) -> str:
    """The page's text as a reader reads it: without scripts, styles, code, outputs and typeset maths."""
    article = dom.find(class_="bd-article") or dom.body or dom
    return " ".join(s for s in article.strings if not any(p.name in NOT_READ for p in s.parents))


def local_target(page_file: Path, url: str) -> Path | None:
    """The file a relative URL of `page_file` names, or None for a data: URL or an in-page anchor."""
    parts = urlsplit(url)
    if parts.scheme == "data" or (not parts.scheme and not parts.path):
        return None
    if parts.scheme == "file":
        return Path(unquote(parts.path))
    return (page_file.parent / unquote(parts.path)).resolve()


# --------------------------------------------------------------------------------------------------------
# Page by page


@pytest.mark.slow
@pytest.mark.parametrize("page", PAGES)
def test_maths_is_rendered(page: str, rendered: dict[str, RenderedPage]):
    dom = rendered[page].dom
    maths = dom.select(".math")
    untypeset = [m.get_text()[:80] for m in maths if not m.find("mjx-container")]
    assert not untypeset, f"{page}: {len(untypeset)} of {len(maths)} formulas left as TeX, e.g. {untypeset[:3]}"
    errors = dom.select('mjx-merror, [data-mml-node="merror"], [data-mjx-error]')
    failed = [e.get("data-mjx-error") or e.get_text()[:80] for e in errors]
    assert not errors, f"{page}: MathJax could not typeset {failed}"
    text = reader_text(dom)
    for raw in (r"\(", r"\[", "$$"):
        at = text.find(raw)
        assert at < 0, f"{page}: raw TeX {raw!r} in the text: …{text[max(0, at - 60):at + 60]}…"
    left = TEX_COMMAND.search(text)
    assert not left, f"{page}: a TeX command outside maths: …{text[max(0, left.start() - 60):left.end() + 60]}…"
    if maths:
        scripts = [s.get("src", "") for s in dom.find_all("script")]
        assert any("_static/mathjax/" in s for s in scripts), f"{page}: MathJax is not the bundled copy: {scripts}"


@pytest.mark.slow
@pytest.mark.parametrize("page", PAGES)
def test_no_tex_is_printed_as_text_in_a_formula(page: str, rendered: dict[str, RenderedPage]):
    """`\\text{cx\\_offset}` prints its backslash: text mode does not read `\\_`."""
    literal = [t.get_text() for t in rendered[page].dom.find_all("mtext") if "\\" in t.get_text()]
    assert not literal, f"{page}: TeX shown as text inside formulas: {literal} (in \\text{{}}, write _ rather than \\_)"


@pytest.mark.slow
@pytest.mark.parametrize("page", PAGES)
def test_display_equations_fit_the_column(page: str, rendered: dict[str, RenderedPage]):
    """A display wider than the text column is cut at its right edge (it scrolls, behind a scroll bar)."""
    overflowing = rendered[page].overflowing
    assert not overflowing, (
        f"{page}: display equations wider than the text column of a {WINDOW[0]}-pixel window (split them into "
        f"lines or displays): {list(overflowing)}"
    )


@pytest.mark.slow
@pytest.mark.parametrize("page", PAGES)
def test_every_image_and_asset_resolves(page: str, rendered: dict[str, RenderedPage]):
    result = rendered[page]
    missing = []
    urls = [img.get("src", "") for img in result.dom.find_all("img")]
    urls += [s["src"] for s in result.dom.find_all("script", src=True)]
    urls += [link["href"] for link in result.dom.find_all("link", href=True) if "stylesheet" in link.get("rel", [])]
    for url in urls:
        target = local_target(result.file, url)
        local = urlsplit(url).scheme in {"", "file"} and target is not None
        if local and not (target.is_file() and target.stat().st_size):
            missing.append(url)
    assert result.dom.find_all("img"), f"{page}: no image on the page"
    assert not missing, f"{page}: files the page names that are not in the build: {missing}"
    assert not result.broken_images, f"{page}: images the browser could not show: {list(result.broken_images)}"
    assert not result.remote_requests, (
        f"{page}: asks the network, which an offline reader does not have, for {list(result.remote_requests)}"
    )
    assert not result.failed_requests, f"{page}: requests that failed: {list(result.failed_requests)}"


@pytest.mark.slow
@pytest.mark.parametrize("page", PAGES)
def test_no_error_is_shown(page: str, rendered: dict[str, RenderedPage]):
    result = rendered[page]
    article = result.dom.find(class_="bd-article") or result.dom.body
    text = article.get_text(" ")
    assert "Traceback (most recent call last)" not in text, f"{page}: a traceback is shown"
    errors = article.select(".output.traceback, .output.error, .system-message, .problematic")
    assert not errors, f"{page}: error output on the page: {[e.get_text()[:200] for e in errors]}"
    warned = [e.get_text()[:200] for e in article.select(".output.stderr") if re.search(r"Error|Warning", e.get_text())]
    assert not warned, f"{page}: a warning or error printed to stderr is shown: {warned}"
    # jupyter-book 1.0 declares sphinx-thebe's settings twice in every page (a harmless defect of the
    # theme: the second `const` is a SyntaxError that nothing depends on); any other uncaught error counts.
    uncaught = [e for e in result.exceptions if "THEBE_JS_URL" not in e]
    assert not uncaught, f"{page}: the page's scripts failed: {uncaught}"


# --------------------------------------------------------------------------------------------------------
# The book as a whole


def links(html_file: Path) -> set[Path]:
    """The local HTML files `html_file` links to (anchors and a meta refresh, as a reader can follow them)."""
    # Only the anchors and meta tags are kept: a chapter's page is megabytes of outputs.
    dom = BeautifulSoup(html_file.read_text(encoding="utf-8"), "html.parser", parse_only=SoupStrainer(["a", "meta"]))
    urls = [a["href"] for a in dom.find_all("a", href=True)]
    for meta in dom.find_all("meta", attrs={"http-equiv": re.compile("refresh", re.I)}):
        if match := re.search(r"url=(\S+)", meta.get("content", ""), flags=re.I):
            urls.append(match.group(1).strip("'\""))
    targets = set()
    for url in urls:
        if urlsplit(url).scheme not in {"", "file"}:
            continue
        target = local_target(html_file, url)
        if target is not None and target.suffix == ".html" and target.is_file():
            targets.add(target)
    return targets


@pytest.mark.slow
def test_every_page_is_reachable_from_the_index(book_html: Path):
    start = (book_html / "index.html").resolve()
    seen, frontier = {start}, [start]
    while frontier:
        for target in links(frontier.pop()):
            if target not in seen:
                seen.add(target)
                frontier.append(target)
    unreachable = [p for p in PAGES if (book_html / f"{p}.html").resolve() not in seen]
    assert not unreachable, f"pages no link leads to from index.html: {unreachable}"


def appendix_files() -> list[str]:
    return sorted(f"book/{p.stem}" for p in (ROOT / "book").glob("[a-z]_*.py"))


@pytest.mark.slow
def test_the_appendices_are_a_part_of_their_own(book_html: Path):
    appendices = appendix_files()
    if not appendices:
        pytest.skip("no appendix chapter (book/<letter>_topic.py) yet")
    parts = {part.get("caption"): [e["file"] for e in part["chapters"]] for part in toc().get("parts", [])}
    assert "Appendices" in parts, f"_toc.yml has no part '- caption: Appendices' (parts: {list(parts)})"
    assert parts["Appendices"] == appendices, "the Appendices part lists exactly the appendices, in letter order"
    assert list(parts)[-1] == "Appendices", "the Appendices part comes after the main chapters"
    # The navigation a reader sees: the caption, then a link to every appendix.
    dom = BeautifulSoup((book_html / f"{toc()['root']}.html").read_text(encoding="utf-8"), "html.parser")
    nav = dom.find(class_="bd-sidebar-primary") or dom
    captions = [c.get_text(strip=True) for c in nav.select(".caption-text")]
    assert "Appendices" in captions, f"the sidebar shows no 'Appendices' part: {captions}"
    hrefs = " ".join(a["href"] for a in nav.find_all("a", href=True))
    assert all(Path(a).name + ".html" in hrefs for a in appendices), "the sidebar links every appendix"


# --------------------------------------------------------------------------------------------------------
# The checks' own tools, on pages written here


def test_reader_text_keeps_the_prose_and_leaves_out_code_and_maths():
    dom = BeautifulSoup(
        '<body><div class="bd-article"><p>Distance <code>\\frac</code> is <b>metric</b>.</p><pre>\\[x\\]</pre>'
        '<span class="math"><mjx-container>\\alpha</mjx-container></span><script>var a = "$$";</script>'
        "<svg><text>\\theta</text></svg><p>Done.</p></div><p>sidebar</p></body>", "html.parser")
    assert reader_text(dom).split() == ["Distance", "is", "metric", ".", "Done."]


def test_links_follow_anchors_and_a_meta_refresh_to_local_pages(tmp_path):
    for name in ("a", "b", "c"):
        (tmp_path / f"{name}.html").write_text("<html></html>")
    page = tmp_path / "index.html"
    page.write_text('<html><head><meta http-equiv="Refresh" content="0; url=a.html"></head><body>'
                    '<a href="b.html#part">b</a><a href="https://example.org/c.html">remote</a>'
                    '<a href="missing.html">gone</a><a href="#top">top</a></body></html>')
    assert links(page) == {tmp_path / "a.html", tmp_path / "b.html"}


@pytest.mark.slow
def test_pages_rendered_in_two_browsers_are_each_their_own(browser: str, tmp_path):
    """Two browsers side by side hand back every page, in the order asked, each with its own DOM."""
    (tmp_path / "shots").mkdir()
    pages = [f"p{i}" for i in range(5)]
    for i, page in enumerate(pages):
        (tmp_path / f"{page}.html").write_text(f"<html><body><h1>page {i}</h1>{'<p>x</p>' * (i * 50)}</body></html>")
    result = render_pages(browser, tmp_path, pages, browsers=2, screenshots=tmp_path / "shots")
    assert list(result) == pages
    assert [r.dom.h1.get_text() for r in result.values()] == [f"page {i}" for i in range(5)]
    assert all((tmp_path / "shots" / f"{page}.png").stat().st_size for page in pages)


@pytest.mark.slow
def test_pages_rendered_in_the_background_are_the_pages_rendered_now(browser: str, tmp_path):
    """What the session's hooks start when the book is built gives what the fixture would render itself."""
    for i in range(3):
        (tmp_path / f"p{i}.html").write_text(f"<html><body><h1>page {i}</h1></body></html>")
    pages = ["p0", "p1", "p2"]
    started = BackgroundRender(browser, tmp_path, pages=pages, screenshots=tmp_path / "shots")
    now = render_all(browser, tmp_path, 1, pages, tmp_path / "shots_now")
    later = started.result()
    assert not started.running() and started.seconds > 0
    assert {p: r.dom.h1.get_text() for p, r in later.items()} == {f"p{i}": f"page {i}" for i in range(3)}
    assert {p: r.dom.h1.get_text() for p, r in now.items()} == {f"p{i}": f"page {i}" for i in range(3)}
    assert sorted(q.name for q in (tmp_path / "shots").iterdir()) == [f"{p}.png" for p in pages]
