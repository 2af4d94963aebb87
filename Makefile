# The two Quickstart commands: `make demo` and `make test`. Each sets up .venv itself.
PYTHON ?= python3
VENV ?= .venv
PY := $(VENV)/bin/python
PIP := $(PY) -m pip --disable-pip-version-check
# The CPU build of PyTorch; a bare `torch` requirement would pull a CUDA build of several GB.
TORCH ?= torch==2.13.0
DEMO_OUT ?= out/demo

.PHONY: demo test test-fast mutation bench lint clean install install-dev

$(VENV)/.core: pyproject.toml
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PIP) install -q --upgrade pip
	$(PIP) install -q "$(TORCH)"
	$(PIP) install -q -e .
	touch $@

$(VENV)/.dev: $(VENV)/.core
	$(PIP) install -q -e ".[dev]"
	touch $@

install: $(VENV)/.core
install-dev: $(VENV)/.dev

demo: $(VENV)/.core
	$(VENV)/bin/wamival demo --out $(DEMO_OUT)

test: $(VENV)/.dev
	$(PY) -m pytest

# The unit tests without those marked slow: the edit-test loop (under 2 minutes here). CI runs `make test`.
test-fast: $(VENV)/.dev
	$(PY) -m pytest tests/unit -m "not slow" -q

# Mutation testing of the numerical core (mutmut, module by module, niced; not part of `make test`).
# MODULES="kalman background" limits it; the per-module scores go to out/mutation/summary.json.
mutation: $(VENV)/.dev
	nice -n 10 $(PY) tools/mutation.py $(MODULES)

bench: $(VENV)/.dev
	for b in bench/*.py; do $(PY) $$b || exit 1; done

lint: $(VENV)/.dev
	$(VENV)/bin/ruff check src tests bench tools

clean:
	rm -rf $(VENV) out .pytest_cache
