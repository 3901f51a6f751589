# Two entry points for a fresh machine (see README): `make demo` and `make test`.
# Both create or reuse .venv and install the package with the CPU build of PyTorch.
PYTHON ?= python3
VENV ?= .venv
PY := $(VENV)/bin/python
# The CPU wheel of torch 2.13.0; any torch in [2.11, 2.15) works (pip install -e . with your own).
TORCH_SPEC ?= torch==2.13.0
DEMO_OUT ?= demo_out

.PHONY: setup demo test bench gpu-check clean

setup: $(VENV)/.installed

$(VENV)/.installed: pyproject.toml
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q "$(TORCH_SPEC)"
	$(PY) -m pip install -q -e ".[test,export,rectify,video]"
	touch $@

demo: setup
	$(VENV)/bin/undeepvo demo --out $(DEMO_OUT)

test: setup
	$(PY) -m pytest -q

bench: setup
	$(VENV)/bin/undeepvo bench --json $(DEMO_OUT)/bench.json

# Every CUDA path in one run of at most 8 minutes, one table (benchmarks/gpu_check.py; --dry-run: CPU).
gpu-check: setup
	$(PY) benchmarks/gpu_check.py

clean:
	rm -rf $(VENV) $(DEMO_OUT) .pytest_cache
