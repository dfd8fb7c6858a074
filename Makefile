# Two commands matter: `make demo` and `make test`. Both bootstrap .venv on their own.
# The interpreter the cell PC runs the daemon on (systemd/README.md: Debian's python3, an
# optimised build) when there is one of 3.11 or later, so that the tests and benchmarks run
# what is deployed; any other python3 otherwise. `make PYTHON=...` chooses another.
SYSTEM_PYTHON := /usr/bin/python3
PYTHON ?= $(shell $(SYSTEM_PYTHON) -c 'import sys; sys.exit(sys.version_info < (3, 11))' 2>/dev/null && echo $(SYSTEM_PYTHON) || echo python3)
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.deps-stamp
LOCK := requirements/lock.txt
PIP_TOOLS := pip-tools==7.6.2
PYTEST_ARGS ?= --durations=25

.PHONY: all demo test check lint typecheck pytest install bench fuzz soak stress proto lock clean

all: test

# Dependencies (runtime, test, dev, plot, and the tools that build the package) go into .venv
# from the lock, exact versions with their hashes, once per change of the lock. The ranges in
# pyproject.toml are for users; the build and the checks run what the lock names, so a new
# release of a tool cannot break a clean clone's `make test`.
$(STAMP): $(LOCK)
	rm -rf $(VENV)
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install --quiet --require-hashes --no-deps -r $(LOCK)
	$(BIN)/pip check
	touch $(STAMP)

# Refresh the lock deliberately: resolve pyproject.toml's ranges (and requirements/build.in)
# to today's newest versions, with hashes. Commit the result after `make test` passes on it.
lock:
	rm -rf build/lock-venv
	$(PYTHON) -m venv build/lock-venv
	build/lock-venv/bin/pip install --quiet "$(PIP_TOOLS)"
	build/lock-venv/bin/pip-compile --quiet --upgrade --generate-hashes --allow-unsafe \
		--strip-extras --no-emit-index-url --no-emit-find-links \
		--extra test --extra dev --extra plot --extra ros2 --extra foxglove -o $(LOCK) pyproject.toml requirements/build.in
	rm -rf build/lock-venv

# Tests run against an installed (non-editable) copy of the package.
install: $(STAMP)
	rm -rf build
	$(BIN)/pip install --quiet --no-deps --no-build-isolation --force-reinstall .
	$(BIN)/pip check

lint: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .
	$(BIN)/python tools/gen_proto.py --check

# The folders map onto ftbridge.* only when installed, so mypy reads them through a tree of
# symlinks laid out as the installed package is.
TYPECHECK_TREE := .typecheck
typecheck: $(STAMP)
	rm -rf $(TYPECHECK_TREE) && mkdir -p $(TYPECHECK_TREE)/ftbridge
	ln -s $(CURDIR)/common/*.py $(CURDIR)/common/py.typed $(TYPECHECK_TREE)/ftbridge/
	for d in daemon drivers estimator sim_devices; do ln -s $(CURDIR)/$$d $(TYPECHECK_TREE)/ftbridge/$$d; done
	MYPYPATH=$(TYPECHECK_TREE) $(BIN)/mypy -p ftbridge
	MYPYPATH=$(TYPECHECK_TREE) $(BIN)/mypy tests bench tools

check: lint typecheck

# The offline tests (pure computation: whole modules or single tests marked) run in two
# processes, each module's in one, the real-time tests after them in one, so no real-time
# test ever shares the machine with another test. pytest exits with 5 when it selects
# nothing (PYTEST_ARGS naming tests of one kind only): not a failure.
PYTEST_WORKERS ?= 2
pytest: install
	$(BIN)/pytest -m offline -n $(PYTEST_WORKERS) --dist loadfile $(PYTEST_ARGS) || [ $$? -eq 5 ]
	$(BIN)/pytest -m "not offline" $(PYTEST_ARGS) || [ $$? -eq 5 ]

test: check pytest

demo: install
	$(BIN)/ftbridge demo

# The nightly fuzz run: every decoder and the dataset reader, 50000 cases each (CI: 1000).
fuzz: install
	FTBRIDGE_FUZZ_EXAMPLES=50000 $(BIN)/pytest tests/test_fuzz.py -p no:cacheprovider

# 30 minutes of the daemon at 1000 Hz with device faults every 4 s (bench/soak-results.json).
soak: install
	$(BIN)/python bench/soak.py --duration 1800

# Every stress of the harness for 60 s each, every compensated sample judged against the
# virtual cell's truth (bench/stress-results.json); `make test` runs them for seconds.
stress: install
	$(BIN)/python bench/stress.py

# About 7 minutes on a 2-core machine: bench/results.json and bench/RESULTS.md.
# BENCH_ARGS=--full runs the end-to-end modes 60 s each and the whole demo (about 15 minutes).
BENCH_ARGS ?=
bench: install
	$(BIN)/python bench/run_all.py $(BENCH_ARGS)

# Regenerate drivers/egm_pb2.py(i) from proto/egm.proto.
proto: $(STAMP)
	$(BIN)/python tools/gen_proto.py

clean:
	rm -rf $(VENV) build *.egg-info
