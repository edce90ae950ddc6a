# The two commands of the README. Each creates .venv (Python >= 3.10) and installs what it needs.
# LIBERO renders headless through MUJOCO_GL=egl, which ttf_vla.envs.libero sets itself.
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
# Pinned: torch 2.13 breaks torchvision (and so timm) beside it; 2.14.1 + 0.29.1 is known to work.
TORCH ?= torch==2.14.1 torchvision==0.29.1
PIP := $(BIN)/python -m pip install --quiet --disable-pip-version-check

# Where `make embedded-model` keeps its demos, runs and evaluation (rerun the target to resume).
WORK ?= /work/data/embedded

.PHONY: demo test bench embedded-model clean

demo: $(VENV)/.core
	$(BIN)/ttf-vla demo

test: $(VENV)/.dev
	$(BIN)/python -m pytest

bench: $(VENV)/.core
	$(BIN)/python benchmarks/step_time.py

# Rebuild the embedded model from nothing (docs/training.md: about 6.5 h on 2 CPU cores, resumable), then
# `$(BIN)/ttf-vla recipe --work $(WORK) --ship` puts it into the package.
embedded-model: $(VENV)/.core
	$(BIN)/ttf-vla recipe --work $(WORK)

$(VENV)/.torch:
	$(PYTHON) -m venv $(VENV)
	$(PIP) $(TORCH)
	touch $@

$(VENV)/.core: $(VENV)/.torch pyproject.toml
	$(PIP) -e ".[libero]"
	touch $@

$(VENV)/.dev: $(VENV)/.core pyproject.toml
	$(PIP) -e ".[dev]"
	touch $@

clean:
	rm -rf $(VENV) out
