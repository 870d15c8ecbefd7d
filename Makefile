# `make quickstart` runs the main job, `make test` the test suite. Both set up .venv first:
# torch (the CPU wheel where there is no CUDA GPU), then diffpour in editable mode.

PYTHON3 ?= python3
VENV ?= .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.diffpour-installed
QUICKSTART_DATA := data/quickstart_pouring.zarr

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

$(QUICKSTART_DATA): | $(STAMP)
	$(PY) -c "from diffpour.dataset.synthetic import write_synthetic_pouring_dataset as w; \
	w('$(QUICKSTART_DATA)', n_episodes=8, episode_length=60, image_shape=(96, 128))"

quickstart: $(STAMP) $(QUICKSTART_DATA)
	$(PY) train.py +experiment=quickstart
