# The two commands of the README. Each creates .venv and installs into it the exact versions, with hashes,
# that CI tested (src/ttf_vla/locks: the demo's set, core + libero, and the tests' set, dev), then this package
# without build isolation (its build backend is locked too). LIBERO renders headless through MUJOCO_GL=egl,
# which ttf_vla.envs.libero sets itself. docs/dependencies.md: the lock, `make lock`, `make check-latest`.
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
PIP := $(BIN)/python -m pip install --quiet --disable-pip-version-check
LOCKS := src/ttf_vla/locks
# The lock is resolved for what CI runs; another interpreter or machine gets a clear refusal, not other wheels.
LOCK_PLATFORM := CPython 3.11 on x86_64 Linux
CHECK_PLATFORM := import platform, sys; ok = sys.implementation.name == "cpython" and sys.version_info[:2] == (3, 11) \
  and sys.platform == "linux" and platform.machine() == "x86_64"; \
  sys.exit(0 if ok else f"the lock ($(LOCKS)) is for $(LOCK_PLATFORM), what CI tests; {sys.executable} is " \
  f"{platform.python_implementation()} {platform.python_version()} on {sys.platform} {platform.machine()}. Pass " \
  "PYTHON=python3.11, or install from the ranges of pyproject.toml instead (untested versions): make unlocked")

# `make lock` resolves pyproject.toml's ranges (and the pins of $(LOCKS)/constraints.in) with uv, keeping the
# versions the lock already has where they still fit; `make lock UPGRADE=1` moves every package to the newest
# version the ranges allow. The tests' set is resolved within the demo's, so the two never disagree.
UV_VERSION := 0.13.15
TOOLS := .venv-tools
UPGRADE ?= 0
LOCK_FLAGS = --quiet --generate-hashes --python-version 3.11 --python-platform x86_64-manylinux_2_28 \
  --custom-compile-command "make lock" -c $(LOCKS)/constraints.in $(if $(filter 1,$(UPGRADE)),--upgrade)

# `make check-latest`: the newest versions the ranges allow, without the lock, in a venv of their own.
LATEST := .venv-latest

# Where `make embedded-model` keeps its demos, runs and evaluation (rerun the target to resume).
WORK ?= work/embedded

# Where `make robustness-study` keeps its episodes (rerun the target to resume). In git, so that a study
# longer than a session resumes on another machine (results/README.md). The one there is run9's, the model
# shipped then: a resume with other weights is refused, so `STUDY=results/NEW` studies the model shipped now.
STUDY ?= results/robustness-study
STUDY_EVAL = $(BIN)/ttf-vla eval libero --tasks 2,3,5,9 --trials 10 --workers 2 --out $(STUDY)
STUDY_SETTINGS = off,libero,pixel-only,attention-only,ttf-kqv

.PHONY: demo test bench lock check-latest unlocked embedded-model robustness-study robustness-study-status clean

demo: $(VENV)/.core
	$(BIN)/ttf-vla demo

test: $(VENV)/.dev
	$(BIN)/python -m pytest

bench: $(VENV)/.core
	$(BIN)/python benchmarks/step_time.py

# Rebuild the embedded model from nothing (docs/training.md: about 9 h of collection and training on 2 CPU
# cores with native bf16, about 12 h with its three evaluations; on a CPU that emulates bf16 the training runs in
# fp32, run1 alone nearer 3 h than 1.5; resumable), then
# `$(BIN)/ttf-vla recipe --work $(WORK) --ship` puts it into the package.
embedded-model: $(VENV)/.core
	$(BIN)/ttf-vla recipe --work $(WORK)

# The robustness study of docs/robustness.md on the embedded model: clean and noise arms (with the noise-aware
# preset), occluders, scene light, camera shake, two LIBERO-PRO suites, MuJoCo 3.17's renderer drift (reproduced
# under 3.3.2); 40 paired episodes per cell. About 21 h on 2 CPU cores (failing episodes run all 280 steps;
# the paraphrased-instruction suite fails throughout);
# resumable; `ttf-vla report $(STUDY)` at any time, `make robustness-study-status` for how far it is.
STUDY_ARMS = \
	"--ttf $(STUDY_SETTINGS),noise-aware --perturb noise:std=0.05,noise:std=0.1" \
	"--ttf $(STUDY_SETTINGS) --perturb-only --perturb occlude:size=0.3,p=0.1,frames=10,occlude:size=0.4,p=0.2,frames=20" \
	"--ttf $(STUDY_SETTINGS) --perturb-only --perturb light:scale=0.5,light:scale=1.4" \
	"--ttf $(STUDY_SETTINGS) --perturb-only --perturb jitter:px=8,jitter:px=12" \
	"--ttf $(STUDY_SETTINGS) --suite libero_object_lan,libero_object_swap" \
	"--ttf $(STUDY_SETTINGS) --perturb-only --perturb texture:marked=1"
robustness-study: $(VENV)/.core
	@for arm in $(STUDY_ARMS); do echo "$(STUDY_EVAL) $$arm"; $(STUDY_EVAL) $$arm || exit 1; done

# How far the study is: each invocation's episodes done per arm, a rough time left, and the totals (runs
# nothing). A failing invocation prints a marker through the pipe, so that the target still fails.
robustness-study-status: $(VENV)/.core
	@for arm in $(STUDY_ARMS); do echo "@@ $$arm"; $(STUDY_EVAL) $$arm --dry-run || { echo "!! failed: $$arm"; break; }; done | awk '\
	  /^@@ / { invocations++; next } \
	  { print } \
	  /^!! failed/ { failed = 1 } \
	  / planned episodes done, / { \
	    if ($$(NF - 13) != "of") { print "cannot read the line above" > "/dev/stderr"; failed = 1; next } \
	    summaries++; done += $$(NF - 14); planned += $$(NF - 12); left += $$(NF - 8); pending += ($$(NF - 8) > 0) } \
	  /^  time left: about / { split($$4, t, ":"); seconds += t[1] * 3600 + t[2] * 60 + t[3]; timed++ } \
	  END { if (failed) exit 1; \
	        if (summaries != invocations) { \
	          printf "read %d summary lines from %d invocations; has the wording of --dry-run changed?\n", summaries, invocations > "/dev/stderr"; \
	          exit 1 } \
	        printf "the whole study: %d of %d planned episodes done, %d to run", done, planned, left; \
	        if (timed) printf ", about %d:%02d:%02d (h:mm:ss) left", seconds / 3600, seconds % 3600 / 60, seconds % 60; \
	        if (timed < pending) printf " (%d invocations without an estimate: nothing timed yet)", pending - timed; \
	        print "" }'

$(VENV)/.core: $(LOCKS)/demo.txt pyproject.toml
	@$(PYTHON) -c '$(CHECK_PLATFORM)'
	$(PYTHON) -m venv $(VENV)
	$(PIP) --require-hashes -r $(LOCKS)/demo.txt
	$(PIP) --no-deps --no-build-isolation -e .
	touch $@

# Then the tests' references that cannot share the lock's resolution (openpi-client wants numpy < 2): pinned with
# hashes, without their dependencies, whose run-time ones dev.txt holds (tests/locks checks it).
$(VENV)/.dev: $(VENV)/.core $(LOCKS)/dev.txt $(LOCKS)/reference.txt
	$(PIP) --require-hashes -r $(LOCKS)/dev.txt
	$(PIP) --require-hashes --no-deps -r $(LOCKS)/reference.txt
	touch $@

lock: $(TOOLS)/bin/uv
	$(TOOLS)/bin/uv pip compile pyproject.toml $(LOCKS)/build.in --extra libero $(LOCK_FLAGS) -o $(LOCKS)/demo.txt
	$(TOOLS)/bin/uv pip compile pyproject.toml $(LOCKS)/build.in --extra dev $(LOCK_FLAGS) -c $(LOCKS)/demo.txt -o $(LOCKS)/dev.txt
	@echo "lock written: $(LOCKS)/demo.txt, $(LOCKS)/dev.txt (then: make clean test demo)"

$(TOOLS)/bin/uv:
	$(PYTHON) -m venv $(TOOLS)
	$(TOOLS)/bin/python -m pip install --quiet --disable-pip-version-check uv==$(UV_VERSION)

# Newest versions within the ranges, no lock: the fast tests, the demo, then every package that moved.
check-latest:
	rm -rf $(LATEST)
	$(PYTHON) -m venv $(LATEST)
	$(LATEST)/bin/python -m pip install --quiet --disable-pip-version-check --upgrade -e ".[dev]"
	$(LATEST)/bin/python -m pip install --quiet --disable-pip-version-check --require-hashes --no-deps -r $(LOCKS)/reference.txt
	$(LATEST)/bin/python -m pytest -q -m "not slow"
	$(LATEST)/bin/ttf-vla demo --out out/demo-latest
	$(LATEST)/bin/ttf-vla doctor --all-packages

# The README's path for an interpreter or machine the lock is not for: pyproject.toml's ranges, untested versions.
unlocked:
	$(PYTHON) -m venv $(VENV)
	$(PIP) -e ".[dev]"
	$(PIP) --require-hashes --no-deps -r $(LOCKS)/reference.txt
	touch $(VENV)/.core $(VENV)/.dev

clean:
	rm -rf $(VENV) $(TOOLS) $(LATEST) out
