# `make quickstart` runs the main job, `make test` the test suite. Both set up .venv first:
# torch (the CPU wheel where there is no CUDA GPU), then diffpour in editable mode.

PYTHON3 ?= python3
VENV ?= .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.diffpour-installed

.PHONY: venv test quickstart

venv: $(STAMP)

# Re-run only when the package metadata changes; pip skips what is already installed.
$(STAMP): pyproject.toml
	@test -x $(PY) || $(PYTHON3) -m venv $(VENV)
	@if command -v nvidia-smi >/dev/null 2>&1 && nvidia-smi >/dev/null 2>&1; then \
		echo "CUDA GPU found: installing torch with CUDA"; \
		$(PY) -m pip install torch; \
	else \
		echo "no CUDA GPU: installing the CPU build torch==2.13.0"; \
		$(PY) -m pip install torch==2.13.0; \
	fi
	$(PY) -m pip install -e '.[dev]'
	@touch $(STAMP)

test: $(STAMP)
	$(PY) -m pytest

# Collects the simulated demonstrations on first use, trains, evaluates in the simulator.
quickstart: $(STAMP)
	$(PY) train.py +experiment=quickstart
