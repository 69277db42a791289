# rl_cli: `make train` sets everything up and runs the quick-start training; `make test` sets up and runs the tests.
PYTHON      ?= python3
VENV        ?= .venv
# torch goes in first, pinned, so that no dependency pulls another build (a multi-GB CUDA one); TORCH_INDEX is
# empty, so the pin comes from the index pip is configured with (this project's machines serve its CPU wheel).
# Where that index gives a CUDA build (PyPI on Linux x86_64 does), take PyTorch's CPU index or another build:
#   make train TORCH_INDEX='--index-url https://download.pytorch.org/whl/cpu'
#   make TORCH_SPEC='torch==2.5.1' TORCH_INDEX='--index-url https://download.pytorch.org/whl/cu124'
TORCH_SPEC  ?= torch==2.13.0
TORCH_INDEX ?=
# what `make test` (and lint, test-fast) installs; `make train` installs the package alone (base: no extras)
EXTRAS      ?= dev
TRAIN_ARGS  ?=
PYTEST_ARGS ?=
# the tests run in this many pytest-xdist processes (2 fills this project's 2-core machine; 0 runs them in one);
# worksteal lets an idle worker take tests queued on the busy one
TEST_WORKERS ?= 2
BENCHMARK_ARGS ?=
MINUTES ?= 120

BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed-$(EXTRAS)
BASE   := $(VENV)/.installed-base
export MUJOCO_GL ?= egl

.PHONY: venv system-deps train test test-fast lint docs bench benchmark benchmark-collect clean

venv: $(STAMP)

# Offscreen MuJoCo rendering (rl-eval video=true, eval.record_video) needs Mesa's EGL; install it where it is missing.
system-deps:
	@ldconfig -p 2>/dev/null | grep -q 'libEGL.so.1' || { \
	  if command -v apt-get >/dev/null && [ "$$(id -u)" = 0 ]; then \
	    apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq libegl1 libgl1 libegl-mesa0 libgbm1; \
	  else echo "warning: libEGL not found: install Mesa EGL (Debian: libegl1 libegl-mesa0) for offscreen video"; fi; }

# .installed-<extras>: the venv with CPU torch first, then the package with those extras ("base": none)
$(VENV)/.installed-%: pyproject.toml | system-deps
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet $(TORCH_INDEX) "$(TORCH_SPEC)"
	$(BIN)/python -m pip install --quiet -e "$(if $(filter base,$*),.,.[$*])"
	touch $@

# a first run needs the package alone (TensorBoard, the MuJoCo tasks, video), not the test, lint, tracker and
# launcher extras
train: $(BASE)
	$(BIN)/rl-train experiment=quickstart $(TRAIN_ARGS)

test: venv
	$(BIN)/python -m pytest -n $(TEST_WORKERS) --dist worksteal $(PYTEST_ARGS)

test-fast: venv
	$(BIN)/python -m pytest -n $(TEST_WORKERS) --dist worksteal -m "not slow" $(PYTEST_ARGS)

lint: venv
	$(BIN)/ruff check .

# the documentation site (docs/, mkdocs.yml) into site/, every warning an error
docs: venv
	NO_MKDOCS_2_WARNING=1 $(BIN)/mkdocs build --strict --site-dir site

bench:
	$(MAKE) venv EXTRAS=dev,bench
	$(BIN)/python benchmarks/sps.py
	$(BIN)/python benchmarks/checkpoint_cost.py
	$(BIN)/python benchmarks/nstep_sps.py

# The MuJoCo benchmark queue (benchmarks/mujoco/queue.csv): start, in the background, the next runs that finish
# within MINUTES; benchmark-collect records the finished ones and rebuilds the report and tables
benchmark: venv
	$(BIN)/python benchmarks/mujoco/run.py --next --minutes $(MINUTES) $(BENCHMARK_ARGS)

benchmark-collect: venv
	$(BIN)/python benchmarks/mujoco/run.py --collect

clean:
	rm -rf $(VENV) build dist site *.egg-info .pytest_cache .ruff_cache
	find . -name __pycache__ -type d -prune -exec rm -rf {} +
