# vla_adapter: one virtual environment at .venv/, everything the tests, recipes and `make eval` need.
PYTHON ?= python3.11
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed

# Caches stay inside the project (never the user's home folder).
export HF_HOME := $(CURDIR)/.cache/huggingface
export PIP_CACHE_DIR := $(CURDIR)/.cache/pip
export MESA_SHADER_CACHE_DIR := $(CURDIR)/.cache/mesa
export MUJOCO_GL ?= egl
export TOKENIZERS_PARALLELISM := false

.PHONY: install test test-slow test-all lint format clean demo bench eval eval-quick eval-multimodal

install: $(STAMP)

$(STAMP): pyproject.toml
	@test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	@# IMPORTANT: the CPU torch first, so nothing below resolves a CUDA build.
	$(PY) -m pip install -q torch==2.13.0
	$(PY) -m pip install -q -e ".[all]"
	@touch $(STAMP)

# The main job: fine-tune the tiny offline Qwen3-VL + flow/INN head on scripted libero_object demos
# (generated on first use into .cache/datasets, reused after). ARGS passes flags and key=value overrides.
demo: install
	$(VENV)/bin/accelerate launch recipes/libero_flow_inn.py $(ARGS)

# The heads compared by inference steps: trains (or reuses outputs/eval_matrix) every registered head (pi,
# groot, flow_inn, maniflow, meanflow, diffusion, l1) on Meta-World and libero_object, evaluates each at steps
# 1, 2, 4, 10 (l1 once) on held-out starts, writes eval/results/ (117 min measured, 2 cores). HEADS=pi,l1 /
# SUITES=metaworld: those heads / suites only (the summary keeps the
# others' results).
HEADS_FLAG = $(if $(HEADS),--heads $(HEADS)) $(if $(SUITES),--suites $(SUITES))
eval: install
	$(VENV)/bin/vla-adapter eval-matrix --preset full $(HEADS_FLAG) $(ARGS)

# A small Meta-World matrix (7 heads; 22 min measured with ARGS="--workers 1" beside another run): eval/results/quick/.
eval-quick: install
	$(VENV)/bin/vla-adapter eval-matrix --preset quick $(HEADS_FLAG) $(ARGS)

# Two-strategy demonstrations (metaworld:reach-around-v3, the column passed left or right) against one-strategy
# ones: which heads keep the modes apart at each step count (7 heads, 2 suites, 50 episodes per cell: about an hour,
# estimated from its job times). eval/results/multimodal/.
eval-multimodal: install
	$(VENV)/bin/vla-adapter eval-matrix --preset multimodal $(HEADS_FLAG) $(ARGS)

# Per-chunk latency of each head at steps 1, 2, 4, 10 behind the same tiny backbone, with ratios; then random-access
# frame reads from a many-episode MP4 (video datasets).
bench: install
	$(VENV)/bin/vla-adapter bench $(ARGS)
	$(PY) eval/video_decode.py

# The test suite without the slow end-to-end checks (the ten slowest tests are listed at the end).
test: install
	$(PY) -m pytest -q -m "not slow" --durations=10

# The slow end-to-end checks (whole recipes, the tiny matrix, served policies); CI runs them after make test.
test-slow: install
	$(PY) -m pytest -q -m slow --durations=10

test-all: test test-slow

lint: install
	$(VENV)/bin/ruff check .
	$(VENV)/bin/ruff format --check .

format: install
	$(VENV)/bin/ruff format .
	$(VENV)/bin/ruff check --fix .

clean:
	rm -rf $(VENV) .cache build *.egg-info
