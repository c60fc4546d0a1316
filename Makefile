# One-command set-up: every target creates .venv when it is missing.
# TORCH pins the PyTorch install; 2.13.0 is the CPU wheel on the project's build machines and a
# normal PyPI release elsewhere. Override with e.g. `make test TORCH="torch==2.5.1"`.
PYTHON ?= python3
VENV   ?= .venv
TORCH  ?= torch==2.13.0
PY      = $(VENV)/bin/python
# pytest-xdist processes of the default test tier (each gets its share of the cores for torch)
JOBS   ?= 2

.PHONY: run test test-e2e test-slow test-all bench clean-venv

$(VENV)/.installed: pyproject.toml Makefile
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet "$(TORCH)"
	$(PY) -m pip install --quiet -e ".[dev]"
	touch $@

run: $(VENV)/.installed
	$(PY) train_eval.py $(ARGS)

# Test tiers (markers in pyproject.toml): `test` is the default tier (addopts: not slow and not e2e,
# plus the doctests), in $(JOBS) pytest-xdist processes; `test-e2e` the end-to-end runs (train_eval.py / report subprocesses, launcher
# sweeps, notebooks, full experiment studies); `test-slow` the real-log runs on the shared data
# sets (they skip where the data are absent); `test-all` every test.
test: $(VENV)/.installed
	$(PY) -m pytest -q -n $(JOBS) $(ARGS)

test-e2e: $(VENV)/.installed
	$(PY) -m pytest -q -m e2e $(ARGS)

test-slow: $(VENV)/.installed
	$(PY) -m pytest -q -m slow $(ARGS)

test-all: $(VENV)/.installed
	$(PY) -m pytest -q -m "slow or e2e or not (slow or e2e)" $(ARGS)

bench: $(VENV)/.installed
	for b in benchmarks/*.py; do $(PY) $$b || exit 1; done

clean-venv:
	rm -rf $(VENV)
