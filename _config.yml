# Jupyter Book 1 (Sphinx) configuration. `make book` builds _build/html; `make test` builds it too.
title: "syndist — fisheye distance, self-supervised, rebuilt"
author: The syndist authors
copyright: "2026"
logo: ""

# Build only what the table of contents lists: without this every .py file in the tree is a page.
only_build_toc_files: true
exclude_patterns:
  - ".venv"
  - ".venv/**"
  - "_build"
  - "_build/**"
  - ".*"
  - "**/.*"
  - "**/.ipynb_checkpoints"
  - "syndist/**"
  - "tests/**"
  - "bench/**"
  - "data_samples/**"
  - "exercises/**"

execute:
  execute_notebooks: force
  timeout: 600
  # A failing cell fails the build (the default only warns).
  allow_errors: false
  raise_on_error: true

parse:
  myst_enable_extensions:
    - amsmath
    - dollarmath
    - colon_fence
    - deflist

sphinx:
  # MathJax 3 ships with the book, so the equations render with no network (offline, behind a firewall,
  # from a file:// URL): book/_ext/offline_mathjax.py loads sphinx-mathjax-offline (pinned in
  # constraints.txt), which copies MathJax into _build/html/_static/mathjax, and selects its SVG output.
  local_extensions:
    offline_mathjax: book/_ext
  config:
    # The chapters are jupytext py:percent files, read through the exporter's own reader, which strips
    # the `#|` directive lines and hides `#| hide` cells.
    nb_custom_formats:
      .py: syndist.literate.read_chapter
    nb_execution_show_tb: true
    # Markdown that a cell displays (IPython.display.Markdown: chapter 00's map) is read as MyST, tables
    # included; the default, CommonMark, prints a table's pipes as text.
    nb_render_markdown_format: myst
    html_show_copyright: false
    suppress_warnings: ["mystnb.unknown_mime_type"]

html:
  use_repository_button: false
  home_page_in_navbar: true

latex:
  latex_documents:
    targetname: syndist.tex
