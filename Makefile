# The README's two commands: `make demo` and `make test`. Both set up .venv first.
VENV ?= .venv
PY := $(VENV)/bin/python
# The CPU build of torch lies on this machine's disk; on a GPU machine override, e.g.
#   make test TORCH_SPEC='torch'
TORCH_SPEC ?= torch==2.13.0
DEMO_OUT ?= out/demo

.PHONY: setup demo test lint bench clean

$(VENV)/.installed: pyproject.toml Makefile
	python3 -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q "$(TORCH_SPEC)"
	$(PY) -m pip install -q -e '.[test]'
	touch $@

setup: $(VENV)/.installed

demo: setup
	$(VENV)/bin/geoalign demo --out $(DEMO_OUT)

test: setup lint
	$(PY) -m pytest -n 2 --dist loadfile --no-loadscope-reorder tests

# ruff (lint + format check) and mypy on the package; part of `make test`
lint: setup
	$(PY) -m ruff check geoalign tests bench
	$(PY) -m ruff format --check geoalign tests bench
	$(PY) -m mypy

bench: setup
	$(PY) bench/bench_sim.py

clean:
	rm -rf $(VENV) out
