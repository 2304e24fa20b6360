"""Sphinx extension: the book's equations render with no network.

`sphinx-mathjax-offline` (PyPI, pinned in constraints.txt) ships MathJax 3.2.2 and copies it into
`_build/html/_static/mathjax`; this extension loads it and switches MathJax's output from CHTML to SVG.
SVG draws every glyph as a path, so no web font has to be fetched: CHTML's fonts are separate files that a
browser may refuse to load from a `file://` page in another folder (Firefox's same-origin rule for local
files), and the book is meant to be read from `_build/html/index.html` as it is.
"""

from __future__ import annotations

from sphinx.application import Sphinx
from sphinx.config import Config

MATHJAX_SCRIPT = "mathjax/tex-svg.js"


def use_svg_output(app: Sphinx, config: Config) -> None:
    """Point Sphinx's MathJax at the bundled SVG build (relative to `_static`)."""
    config.mathjax_path = MATHJAX_SCRIPT


def setup(app: Sphinx) -> dict:
    app.setup_extension("sphinx.ext.mathjax")
    app.setup_extension("sphinx-mathjax-offline")
    # After sphinx-mathjax-offline's own setup, which sets the CHTML build.
    app.connect("config-inited", use_svg_output)
    return {"parallel_read_safe": True, "parallel_write_safe": True}
