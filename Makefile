# The two commands: `make demo` (the main job) and `make test`. Both create .venv and install what they need.
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
PIP := $(PY) -m pip

.PHONY: demo test lint bench clean

$(VENV)/.runtime: pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(PIP) install -q --upgrade pip
	$(PIP) install -q -e '.[report]'
	touch $@

# torch==2.13.0 is the CPU build that lies on this machine's disk; any other spec downloads CUDA builds.
$(VENV)/.dev: $(VENV)/.runtime
	$(PIP) install -q torch==2.13.0
	$(PIP) install -q -e '.[dev,train,report,view]'
	touch $@

demo: $(VENV)/.runtime
	$(VENV)/bin/dmca launch --scenario circle --agents 10 --policy dmca --comm learned --out out/demo

test: $(VENV)/.dev
	$(VENV)/bin/ruff check .
	$(PY) -m pytest -q

lint: $(VENV)/.dev
	$(VENV)/bin/ruff check .

bench: $(VENV)/.dev
	$(PY) bench/bench_engine.py
	$(PY) bench/bench_orca.py
	$(PY) bench/bench_decision.py

clean:
	rm -rf $(VENV) out
