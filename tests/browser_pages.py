"""The book's pages in headless Chromium, for tests/test_browser.py and the session's hooks (tests/conftest.py).

Headless Chromium, driven over the DevTools protocol, loads each page of `_toc.yml` from `file://` with
every connection refused (a dead proxy, and no host name resolves), waits for its images and for MathJax,
then reads the DOM and measures the laid-out page (`RenderedPage`); `render_pages` renders a list of pages
in one or more browsers side by side. `make test` starts it as soon as the book is built, beside the tests
that are still running (`BackgroundRender`), so that the page checks only read the result.
"""

from __future__ import annotations

import base64
import json
import os
import shutil
import subprocess
import tempfile
import threading
import time
import urllib.request
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from queue import Empty, Queue
from urllib.parse import urlsplit

import pytest
import websocket
import yaml
from bs4 import BeautifulSoup

ROOT = Path(__file__).resolve().parents[1]
SCREENSHOTS = ROOT / "_build" / "screenshots"
BROWSERS = ("chromium", "chromium-browser", "google-chrome", "google-chrome-stable")
WINDOW = (1280, 900)  # a laptop's browser window: the layout (and what overflows) is measured at this width
SCREENSHOT_HEIGHT = 8_000  # CSS pixels from the top of each page, saved at half scale
NO_NETWORK = [
    "--proxy-server=127.0.0.1:9",  # every request goes to a port nothing listens on
    "--host-resolver-rules=MAP * ~NOTFOUND",  # and no host name resolves
]


def toc() -> dict:
    return yaml.safe_load((ROOT / "_toc.yml").read_text(encoding="utf-8"))


def toc_pages() -> list[str]:
    """Every page of the book, the root first, in reading order."""
    pages = [toc()["root"]]
    for part in toc().get("parts", []):
        pages += [entry["file"] for entry in part["chapters"]]
    return pages


PAGES = toc_pages()


def find_browser() -> str | None:
    """Chromium's path: `$CHROMIUM` if set, else the first of the usual names on `PATH`."""
    names = [os.environ["CHROMIUM"]] if os.environ.get("CHROMIUM") else BROWSERS
    return next((path for name in names if (path := shutil.which(name))), None)


@dataclass(frozen=True)
class RenderedPage:
    """One page after its scripts ran, as the browser holds it, and what happened while it loaded."""

    page: str
    file: Path
    dom: BeautifulSoup  # the DOM as Chromium serialises it, MathJax's output included
    overflowing: tuple[str, ...]  # display equations wider than their column, by their text
    broken_images: tuple[str, ...]  # <img> the browser could not decode (src)
    failed_requests: tuple[str, ...]  # URLs the page asked for and did not get
    remote_requests: tuple[str, ...]  # http(s) URLs the page asked for (an offline reader has none)
    exceptions: tuple[str, ...]  # uncaught script errors


# Run in the page once it has loaded and MathJax has typeset: what only a laid-out page can tell.
MEASURE = """(async () => {
  if (window.MathJax && MathJax.startup && MathJax.startup.promise) { await MathJax.startup.promise; }
  await document.fonts.ready;
  const tex = (e) => (e.querySelector('mjx-assistive-mml') || e).textContent.slice(0, 120);
  return JSON.stringify({
    // The display's own box scrolls (MathJax sets overflow: auto on it) inside a column that clips.
    overflowing: [...document.querySelectorAll('div.math')]
      .filter((m) => [m, ...m.querySelectorAll('mjx-container')].some((e) => e.scrollWidth > e.clientWidth + 1))
      .map(tex),
    broken_images: [...document.images]
      .filter((i) => !i.complete || i.naturalWidth === 0).map((i) => i.getAttribute('src')),
    height: document.documentElement.scrollHeight,
    html: document.documentElement.outerHTML,
  });
})()"""


class Chromium:
    """Headless Chromium driven over the DevTools protocol (one browser, one tab, page after page).

    Started with every connection refused (`NO_NETWORK`); this process talks to it on the loopback port
    Chromium writes to `DevToolsActivePort`, which the browser's proxy setting does not touch.
    """

    def __init__(self, path: str):
        self.profile = tempfile.TemporaryDirectory(prefix="syndist-chromium-")
        self.process = subprocess.Popen(
            [
                path, "--headless", "--no-sandbox", "--disable-gpu", "--disable-dev-shm-usage", "--hide-scrollbars",
                "--no-first-run", "--no-default-browser-check", f"--user-data-dir={self.profile.name}",
                "--remote-debugging-port=0", "--remote-allow-origins=*", *NO_NETWORK,
                f"--window-size={WINDOW[0]},{WINDOW[1]}", "about:blank",
            ],
            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
        )
        port_file = Path(self.profile.name) / "DevToolsActivePort"
        deadline = time.monotonic() + 60
        while not (port_file.is_file() and port_file.read_text().strip()):
            if self.process.poll() is not None or time.monotonic() > deadline:
                self.close()
                raise RuntimeError(f"Chromium ({path}) did not start its DevTools endpoint")
            time.sleep(0.1)
        port = port_file.read_text().split()[0]
        no_proxy = urllib.request.build_opener(urllib.request.ProxyHandler({}))
        targets = json.loads(no_proxy.open(f"http://127.0.0.1:{port}/json/list", timeout=30).read())
        page = next(t for t in targets if t["type"] == "page")
        self.socket = websocket.create_connection(page["webSocketDebuggerUrl"], timeout=120, suppress_origin=True)
        self.next_id = 0
        self.events: list[dict] = []
        for domain in ("Page", "Runtime", "Network"):
            self.call(f"{domain}.enable")

    def call(self, method: str, **params) -> dict:
        """Send one DevTools command and return its result; events that arrive meanwhile are kept."""
        self.next_id += 1
        self.socket.send(json.dumps({"id": self.next_id, "method": method, "params": params}))
        while True:
            message = json.loads(self.socket.recv())
            if message.get("id") == self.next_id:
                if "error" in message:
                    raise RuntimeError(f"{method}: {message['error']}")
                return message["result"]
            self.events.append(message)

    def wait_for(self, event: str, timeout: float = 120) -> None:
        deadline = time.monotonic() + timeout
        while not any(e.get("method") == event for e in self.events):
            if time.monotonic() > deadline:
                raise TimeoutError(event)
            self.events.append(json.loads(self.socket.recv()))

    def render(self, page: str, file: Path, screenshot: Path) -> RenderedPage:
        """Load `file`, wait for its images and MathJax, measure it and save a screenshot."""
        self.events.clear()
        self.call("Page.navigate", url=file.as_uri())
        self.wait_for("Page.loadEventFired")
        measured = json.loads(self.call("Runtime.evaluate", expression=MEASURE, awaitPromise=True,
                                        returnByValue=True)["result"]["value"])
        # The top of the page at half scale (a whole chapter is tens of thousands of pixels tall).
        height = min(measured["height"], SCREENSHOT_HEIGHT)
        shot = self.call("Page.captureScreenshot", format="png", captureBeyondViewport=True,
                         clip={"x": 0, "y": 0, "width": WINDOW[0], "height": height, "scale": 0.5})
        screenshot.write_bytes(base64.b64decode(shot["data"]))
        requested = {e["params"]["requestId"]: e["params"]["request"]["url"]
                     for e in self.events if e.get("method") == "Network.requestWillBeSent"}
        failed = [requested.get(e["params"]["requestId"], "?") for e in self.events
                  if e.get("method") == "Network.loadingFailed"]
        exceptions = [e["params"]["exceptionDetails"].get("exception", {}).get("description")
                      or e["params"]["exceptionDetails"].get("text", "") for e in self.events
                      if e.get("method") == "Runtime.exceptionThrown"]
        return RenderedPage(
            page=page, file=file,
            dom=BeautifulSoup(measured["html"], "html.parser"),
            overflowing=tuple(measured["overflowing"]),
            broken_images=tuple(measured["broken_images"]),
            failed_requests=tuple(failed),
            remote_requests=tuple(u for u in requested.values() if urlsplit(u).scheme in {"http", "https"}),
            exceptions=tuple(exceptions),
        )

    def close(self) -> None:
        if getattr(self, "socket", None) is not None:
            self.socket.close()
        self.process.terminate()
        try:
            self.process.wait(timeout=30)
        except subprocess.TimeoutExpired:
            self.process.kill()
        self.profile.cleanup()


def render_pages(browser: str, book_html: Path, pages: list[str], browsers: int,
                 screenshots: Path = SCREENSHOTS) -> dict[str, RenderedPage]:
    """Render `pages` in `browsers` Chromium processes side by side, each taking the next page from one
    queue, the largest files first (so that no browser is left with a long chapter at the end); the
    result keeps the order of `pages`. Each page still loads alone in its own tab: two browsers are two
    readers, and what one measures does not depend on the other. Each page's screenshot goes to
    `screenshots`."""
    queue = Queue()
    for page in sorted(pages, key=lambda p: -(book_html / f"{p}.html").stat().st_size):
        queue.put(page)
    done: dict[str, RenderedPage] = {}

    def work() -> None:
        chromium = Chromium(browser)
        try:
            while True:
                try:
                    page = queue.get_nowait()
                except Empty:
                    return
                shot = screenshots / f"{page.replace('/', '_')}.png"
                done[page] = chromium.render(page, book_html / f"{page}.html", shot)
        finally:
            chromium.close()

    with ThreadPoolExecutor(max_workers=browsers) as pool:
        for worker in [pool.submit(work) for _ in range(browsers)]:
            worker.result()  # a browser that failed fails the caller, with its error
    return {page: done[page] for page in pages}




class BackgroundRender:
    """`render_all` in a thread of its own, started now and read later: the session's hooks start it when
    the book build ends, while the other tests still run on one core, and the page checks take its result.

    Args:
        browser: Chromium's path.
        book_html: the built book's folder (holding `index.html`).
        browsers: Chromium processes side by side.
        pages, screenshots: as for `render_all`.
    """

    def __init__(self, browser: str, book_html: Path, browsers: int = 1, pages: list[str] | None = None,
                 screenshots: Path = SCREENSHOTS):
        self.book_html = book_html.resolve()
        self.started, self.seconds = time.monotonic(), None
        self._result: dict[str, RenderedPage] | None = None
        self._error: BaseException | None = None
        self._thread = threading.Thread(target=self._run, args=(browser, browsers, pages, screenshots),
                                        name="syndist-render", daemon=True)
        self._thread.start()

    def _run(self, browser: str, browsers: int, pages: list[str] | None, screenshots: Path) -> None:
        try:
            self._result = render_all(browser, self.book_html, browsers, pages, screenshots)
        except BaseException as error:  # re-raised in the thread that asks for the pages
            self._error = error
        finally:
            self.seconds = time.monotonic() - self.started

    def running(self) -> bool:
        """Whether the pages are still being rendered (it does not wait)."""
        return self._thread.is_alive()

    def wait(self, timeout: float | None = None) -> None:
        """Wait for the rendering to end, at most `timeout` seconds."""
        self._thread.join(timeout)

    def result(self) -> dict[str, RenderedPage]:
        """The rendered pages, once the thread has finished (re-raises its error)."""
        self._thread.join()
        if self._error is not None:
            raise self._error
        return self._result


def render_all(browser: str, book_html: Path, browsers: int, pages: list[str] | None = None,
               screenshots: Path = SCREENSHOTS) -> dict[str, RenderedPage]:
    """`pages` (default: every toc page) rendered once, keyed by their toc name (`book/01_fisheye_geometry`),
    their screenshots into `screenshots`, emptied first."""
    shutil.rmtree(screenshots, ignore_errors=True)
    screenshots.mkdir(parents=True)
    return render_pages(browser, book_html, PAGES if pages is None else pages, browsers, screenshots)


BACKGROUND_RENDER = pytest.StashKey[BackgroundRender]()
"""Where tests/conftest.py keeps the rendering it started (`config.stash`)."""
