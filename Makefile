# scenerep: `make demo` (train + evaluate + render) and `make test` on a fresh clone.
PYTHON ?= python3
VENV   := .venv
PY     := $(VENV)/bin/python
PIP    := $(PY) -m pip
STAMP  := $(VENV)/.installed
DEMO_DIR ?= runs/demo

.PHONY: install test test-slow demo bench docs clean

$(PY):
	$(PYTHON) -m venv $(VENV)
	$(PIP) install --quiet --upgrade pip

# torch is pinned and installed first: an unpinned torch would pull a multi-GB CUDA build.
# The extras the tests cover are installed too: SMARTS (SUMO from the eclipse-sumo wheel, with
# the versions frozen in constraints-smarts.txt), Ray Tune (sweeps), rliable (reports) and
# Stable-Baselines3 (bench train) and the docs tools (make docs);
# then a check says which system libraries (apt-get) the headless sumo binary still lacks, if any.
$(STAMP): $(PY) pyproject.toml constraints-smarts.txt
	$(PIP) install --quiet torch==2.13.0
	$(PIP) install --quiet -c constraints-smarts.txt -e '.[test,smarts,ray,report,bench,docs]'
	-$(PY) -m scenerep.backends.smarts.runtime
	touch $(STAMP)

install: $(STAMP)

test: install
	$(PY) -m pytest -q

test-slow: install
	$(PY) -m pytest -q -m slow

demo: install
	$(VENV)/bin/scenerep demo --out $(DEMO_DIR)

bench: install
	$(VENV)/bin/scenerep bench env

# The manual into site/: --strict fails on a broken link, a page missing from the nav, an
# unresolved API reference or a docstring it cannot render. (The two variables silence
# banners that plugins print about MkDocs 2.0; they change nothing in the build.)
docs: install
	NO_MKDOCS_2_WARNING=1 DISABLE_MKDOCS_2_WARNING=true $(VENV)/bin/mkdocs build --strict --site-dir site

# Removes the environment and caches only, never a run: the README's commands train into
# runs/ (hours of work). To delete runs, do it by hand, e.g. `rm -rf runs/demo` (or `rm -rf runs`).
clean:
	rm -rf $(VENV) .pytest_cache .mypy_cache .ruff_cache build dist site src/*.egg-info
	find src tests scripts -name __pycache__ -type d -prune -exec rm -rf {} +
