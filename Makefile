# The README's two commands: `make demo` and `make test`. Both build .venv first, so on a fresh
# machine they are the whole setup.
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: demo test lint typecheck bench clean

$(STAMP): pyproject.toml
	$(PY) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip
	# Older venvs have the contrib wheel; both install the same cv2 package, so it goes first.
	$(BIN)/pip uninstall --quiet --yes opencv-contrib-python-headless 2>/dev/null || true
	$(BIN)/pip install --quiet -e '.[test]'
	touch $(STAMP)

$(VENV): $(STAMP)

demo: $(VENV)
	$(BIN)/seedloc demo

# mypy sees the three folders under their installed names through a tree of symlinks, and the test kit
# (testkit/, shared by tests and benchmarks) beside them under its own name.
typecheck: $(VENV)
	mkdir -p build/mypy/seedloc
	for d in drivers estimator service; do ln -sfn ../../../$$d build/mypy/seedloc/$$d; done
	ln -sfn ../../testkit build/mypy/testkit
	cd build/mypy && ../../$(BIN)/mypy --config-file ../../pyproject.toml seedloc testkit

# The suite on xdist workers, two unless the machine has more cores (at most 8: tests/hil/support.py
# gives each worker its own block of ports). Much of it waits on real-time emulators and daemons, so two
# workers halve it even on two cores. Three or four were a little faster on two cores (234 and 225–262 s
# against 276 s, 2026-12-18) but put the timing-sensitive tests under enough load to fail three of the
# last four runs with them (docs/benchmarks.md). --dist loadfile keeps each file on one worker: several
# files share a daemon, a browser or a fault campaign in a module fixture, and their tests run in order
# against it (one stops the daemon at the end). TEST_WORKERS=0 runs it in this process.
TEST_WORKERS ?= $(shell n=$$(nproc 2>/dev/null || echo 2); echo $$(( n < 2 ? 2 : (n > 8 ? 8 : n) )))

# mypy runs beside the tests (a cold cache takes a core for ~10 s while the first tests wait on real
# time); its report follows theirs, and either failing fails the target.
test: $(VENV)
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .
	@mkdir -p build
	@$(MAKE) --no-print-directory typecheck > build/typecheck.log 2>&1 & tc=$$!; \
	$(BIN)/pytest -q -n $(TEST_WORKERS) --dist loadfile; rc=$$?; \
	wait $$tc; trc=$$?; echo "--- make typecheck:"; cat build/typecheck.log; \
	[ $$rc -eq 0 ] && [ $$trc -eq 0 ]

lint: $(VENV) typecheck
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .

# The figures in docs/benchmarks.md (about three hours on 2 cores); each module's --help tells its options.
bench: $(VENV)
	$(BIN)/python -m benchmarks.accuracy --runs 30
	$(BIN)/python -m benchmarks.honesty --runs 50 --families all --jobs 2 --duration 60 --live-seconds 30
	$(BIN)/python -m benchmarks.live --runs 20 --moving-runs 10 --plot docs/live-s1-s2.png
	$(BIN)/python -m benchmarks.fastpath --seconds 60
	$(BIN)/python -m benchmarks.fastpath --seconds 60 --worker
	$(BIN)/python -m benchmarks.wakeups
	$(BIN)/python -m benchmarks.import_rss
	$(BIN)/python -m benchmarks.daemon --seconds 60
	$(BIN)/python -m benchmarks.daemon --seconds 60 --camera file
	$(BIN)/python -m benchmarks.daemon --seconds 60 --camera synthetic
	$(BIN)/python -m benchmarks.ndi_driver --seconds 60
	$(BIN)/python -m benchmarks.probe_driver
	$(BIN)/python -m benchmarks.camera --frames 20
	$(BIN)/python -m benchmarks.soak
	$(BIN)/python -m benchmarks.soak --control
	$(BIN)/python -m benchmarks.fuzz --examples 100000
	$(BIN)/python -m benchmarks.day --hours 24
	$(BIN)/python -m benchmarks.ui --seconds 60
	$(BIN)/python -m benchmarks.igtl --seconds 20
	$(BIN)/python -m benchmarks.igtl --source --seconds 600
	$(BIN)/python -m benchmarks.navigation --seconds 30 --runs 3

clean:
	rm -rf $(VENV) build *.egg-info
