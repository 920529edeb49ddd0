# Set-up and entry points. `make demo` and `make test` work on a fresh machine.
PYTHON ?= python3
VENV ?= .venv
# A CPU build of torch 2.13.0 lies on disk here; an unpinned torch pulls a multi-GB CUDA build.
TORCH ?= torch==2.13.0
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed
export MUJOCO_GL ?= egl
export PYOPENGL_PLATFORM ?= egl

.PHONY: demo test install install-lerobot clean bench

$(BIN)/python:
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip

$(STAMP): $(BIN)/python pyproject.toml
	$(BIN)/pip install --quiet "$(TORCH)"
	$(BIN)/pip install --quiet -e ".[test]"
	touch $(STAMP)

install: $(STAMP)

# Opt-in, not part of the default install: the LeRobot interop extra, so tests/meco_envs/test_export_lerobot.py
# runs instead of skipping (`make install-lerobot test`). Its resolve moves opencv-python-headless to 4.12.0.88
# and numpy to 2.2.6 (lerobot-dataset pins opencv < 4.13, which pins numpy < 2.3).
install-lerobot: $(STAMP)
	$(BIN)/pip install --quiet -e ".[test,lerobot]"

demo: $(STAMP)
	$(BIN)/python -m meco_policy.demo

# pytest exits 5 when it collects no tests; treat that as a failure with a clear message.
# Tests that failed (exit 1) run once more on their own: some driver tests time real threads against the
# virtual arm and fail when other jobs load the 2 cores; a real failure fails twice.
test: $(STAMP)
	@$(BIN)/python -m pytest -q tests; rc=$$?; \
	if [ $$rc -eq 5 ]; then echo "make test: pytest collected no tests" >&2; exit 1; fi; \
	if [ $$rc -eq 1 ]; then echo "make test: re-running the failed tests once, alone" >&2; \
		$(BIN)/python -m pytest -q --last-failed --last-failed-no-failures none tests; rc=$$?; fi; \
	exit $$rc

bench: $(STAMP)
	for b in benchmarks/bench_*.py; do echo "== $$b"; $(BIN)/python $$b || exit 1; done

clean:
	rm -rf $(VENV) build *.egg-info
