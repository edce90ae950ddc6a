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

# Where `make robustness-study` keeps its episodes (rerun the target to resume). In git, so that a study
# longer than a session resumes on another machine (results/README.md). The one there is run9's, the model
# shipped then: a resume with other weights is refused, so `STUDY=results/NEW` studies the model shipped now.
STUDY ?= results/robustness-study
STUDY_EVAL = $(BIN)/ttf-vla eval libero --tasks 2,3,5,9 --trials 10 --workers 2 --out $(STUDY)
STUDY_SETTINGS = off,libero,pixel-only,attention-only,ttf-kqv

.PHONY: demo test bench embedded-model robustness-study robustness-study-status clean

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
