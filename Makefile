# Two commands on a fresh machine: `make demo` and `make test`.
SHELL := /bin/bash
PY ?= python3.11
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.setup-stamp
WORKSPACE ?= demo-workspace
PYTEST_ARGS ?=

.PHONY: setup demo test test-fast models serve stop bench clean wheelhouse

# The venv is refreshed only when pyproject.toml changed (a quick no-op otherwise).
$(STAMP): pyproject.toml
	@test -x $(BIN)/python || $(PY) -m venv $(VENV)
	@$(BIN)/python -m pip install -q --upgrade pip
	@$(BIN)/python -c "import torch, torchvision; assert torch.__version__.startswith('2.14.1')" 2>/dev/null \
	  || $(BIN)/pip install -q torch==2.14.1 torchvision==0.29.1
	@$(BIN)/pip install -q -e ".[orchestration,models,dev]"
	@touch $(STAMP)

setup: $(STAMP)

demo: $(STAMP)
	$(BIN)/egopressure demo $(WORKSPACE)

# Two pytest-xdist workers (CI has 2 cores); PYTEST_WORKERS=0 runs in one process.
PYTEST_WORKERS ?= 2
XDIST = $(if $(filter 0,$(PYTEST_WORKERS)),,-n $(PYTEST_WORKERS) --dist loadgroup --no-loadscope-reorder)

test: $(STAMP)
	$(BIN)/python -m pytest $(XDIST) --durations=30 $(PYTEST_ARGS)

test-fast: $(STAMP)
	$(BIN)/python -m pytest $(XDIST) -m "not slow and not services" $(PYTEST_ARGS)

# The local service (docs/operations.md): Prefect server, MLflow server, Dask
# scheduler + workers and the deployments, all on 127.0.0.1; PID files in .run/.
INBOX ?= inbox
SERVE_ARGS ?=
serve: $(STAMP)
	@$(BIN)/python -m deployments.service start --inbox $(INBOX) --workspace $(WORKSPACE) $(SERVE_ARGS)

stop:
	@$(BIN)/python -m deployments.service stop

# The MediaPipe hand-landmark backend: downloads the mediapipe wheel from PyPI
# (build time only) and converts its tflite model to models/hand_landmark_full.onnx.
models: $(STAMP)
	$(BIN)/python scripts/build_mediapipe_onnx.py models

# Every wheel the image (infra/Dockerfile) installs, for an offline build, into
# wheelhouse/ with its requirements.lock (scripts/build_wheelhouse.py; needs the
# package registry, not the venv). WHEELHOUSE_ARGS: e.g. --torch-index URL.
WHEELHOUSE_ARGS ?=
wheelhouse:
	$(PY) scripts/build_wheelhouse.py wheelhouse $(WHEELHOUSE_ARGS)

clean:
	rm -rf $(WORKSPACE) .pytest_cache
