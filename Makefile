# One command does the set-up: every target below creates .venv (and installs the project) when needed.
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed-stamp
NB := _build/nbval
# Two cores: keep torch from oversubscribing them when pytest and a kernel run at once.
export OMP_NUM_THREADS ?= 2
export PYDEVD_DISABLE_FILE_VALIDATION := 1

.PHONY: help install test unit notebooks book lab export check lint bench demo clean

help:
	@echo "make test   export check, ruff, pytest: every test, the exercises, the book build (every chapter executed"
	@echo "            once, failing on a failing cell) and its pages in headless Chromium (_build/screenshots)"
	@echo "make unit   the fast tier: every test that neither trains, runs a command end to end nor builds the book"
	@echo "make book   the rendered Jupyter Book in _build/html"
	@echo "make browser  the pages of the book that make book built, checked in headless Chromium"
	@echo "make lab    JupyterLab on the repository (book/*.py open as notebooks)"
	@echo "make export write syndist/ and exercises/ from the chapters"
	@echo "make bench  run the benchmarks in bench/"
	@echo "make demo   render a small synthetic dataset, train SynDistNet on the CPU for 10 minutes, evaluate it"

$(STAMP): pyproject.toml constraints.txt
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	# torch is pinned by constraints.txt (2.13.0): the CPU build; an unpinned torch pulls a multi-GB CUDA build.
	$(BIN)/python -m pip install --quiet -c constraints.txt -e '.[dev]'
	touch $@

install: $(STAMP)

export: $(STAMP)
	$(BIN)/syndist export

check: $(STAMP)
	$(BIN)/syndist export --check

lint: $(STAMP)
	$(BIN)/ruff check syndist tests bench book exercises/solutions scripts

# Chapters and exercise solutions as notebooks, to run one under nbval while working on it (nbval reads .ipynb
# only; they carry no outputs, so the chapters' own check cells are what is checked). make test does not use
# them: its book build executes every chapter once and fails on a failing cell.
notebooks: $(STAMP)
	rm -rf $(NB)
	$(BIN)/python -m syndist.literate notebooks $(NB)

# Every temporary file of the tests and the chapters' kernels goes to $(TESTTMP), emptied before and removed
# after a passing run: nothing is left in /tmp from one run to the next. The chapters run once, in the book
# build of tests/conftest.py (book_html), which fails naming the chapter and the cell.
TESTTMP := _build/tmp
test: check lint
	rm -rf $(TESTTMP) && mkdir -p $(TESTTMP)
	TMPDIR=$(abspath $(TESTTMP)) $(BIN)/python -m pytest tests -p no:cacheprovider
	rm -rf $(TESTTMP)

# The fast tier: leaves out the tests marked slow (the book build, the browser) and train (training runs,
# commands run end to end); see pyproject.toml's markers.
unit: $(STAMP)
	$(BIN)/python -m pytest tests -m "not slow and not train" -p no:cacheprovider

book: $(STAMP)
	$(BIN)/jupyter-book build --all .
	@echo "open _build/html/index.html"

# tests/test_browser.py alone, on the book just built (make test builds it inside pytest instead).
.PHONY: browser
browser: book
	SYNDIST_BOOK_HTML=_build/html $(BIN)/python -m pytest tests/test_browser.py -p no:cacheprovider

lab: $(STAMP)
	$(BIN)/jupyter lab --notebook-dir=.

bench: $(STAMP)
	for f in bench/[a-z]*.py; do echo "== $$f"; $(BIN)/python $$f || exit 1; done

# The README's main job (chapter 09): data/demo, then runs/demo/{log.jsonl,metrics.json,learning_curve.png,predictions/}
demo: $(STAMP)
	BIN=$(BIN) bash scripts/demo.sh

clean:
	rm -rf _build .pytest_cache .ruff_cache
