# scenerep: `make demo` (train + evaluate + render) and `make test` on a fresh clone.
PYTHON ?= python3
VENV   := .venv
PY     := $(VENV)/bin/python
PIP    := $(PY) -m pip
STAMP  := $(VENV)/.installed
DEMO_DIR ?= runs/demo

.PHONY: install test test-slow demo bench clean

$(PY):
	$(PYTHON) -m venv $(VENV)
	$(PIP) install --quiet --upgrade pip

# torch is pinned and installed first: an unpinned torch would pull a multi-GB CUDA build.
# The SMARTS extra (SUMO from the eclipse-sumo wheel) is installed so the tests cover the
# smarts backend, with the versions frozen in constraints-smarts.txt; then a check says
# which system libraries (apt-get) its headless sumo binary still lacks, if any.
$(STAMP): $(PY) pyproject.toml constraints-smarts.txt
	$(PIP) install --quiet torch==2.13.0
	$(PIP) install --quiet -c constraints-smarts.txt -e '.[test,smarts]'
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

clean:
	rm -rf $(VENV) runs .pytest_cache
