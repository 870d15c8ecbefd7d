# `make quickstart` runs the main job, `make test` the test suite (`make test-fast`: the tests
# not marked slow). They set up .venv first:
# torch (the CPU wheel where there is no CUDA GPU), then diffpour in editable mode.

PYTHON3 ?= python3
VENV ?= .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.diffpour-installed
# The tested version of every dependency; see constraints.txt.
PIP_INSTALL := $(PY) -m pip install -c constraints.txt

.PHONY: venv test test-fast quickstart lock

venv: $(STAMP)

# Re-run only when the package metadata changes; pip skips what is already installed.
$(STAMP): pyproject.toml constraints.txt
	@test -x $(PY) || $(PYTHON3) -m venv $(VENV)
	@if command -v nvidia-smi >/dev/null 2>&1 && nvidia-smi >/dev/null 2>&1; then \
		echo "CUDA GPU found: installing torch with CUDA"; \
		$(PIP_INSTALL) torch; \
	else \
		echo "no CUDA GPU: installing the CPU build torch==2.13.0"; \
		$(PIP_INSTALL) torch==2.13.0; \
	fi
	$(PIP_INSTALL) -e '.[dev]'
	@touch $(STAMP)

# After upgrading a dependency in .venv and passing the suite: record the new versions.
lock:
	@head -3 constraints.txt > constraints.txt.new
	$(PY) -m pip freeze --exclude-editable | grep -v -i '^diffpour' \
		| sed 's/^torch==\([^+]*\)+.*/torch==\1/' >> constraints.txt.new
	mv constraints.txt.new constraints.txt

test: $(STAMP)
	$(PY) -m pytest

# The loop while editing: the suite less its `slow` tests (trainings, sweeps, simulated
# demonstrations, the notebook), which `make test` and CI still run.
test-fast: $(STAMP)
	$(PY) -m pytest -m "not slow"

# Collects the simulated demonstrations on first use, trains, evaluates in the simulator.
quickstart: $(STAMP)
	$(PY) train.py +experiment=quickstart
