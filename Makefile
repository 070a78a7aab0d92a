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
	$(BIN)/pip install --quiet -e '.[test]'
	touch $(STAMP)

$(VENV): $(STAMP)

demo: $(VENV)
	$(BIN)/seedloc demo

# mypy sees the three folders under their installed names through a tree of symlinks.
typecheck: $(VENV)
	mkdir -p build/mypy/seedloc
	for d in drivers estimator service; do ln -sfn ../../../$$d build/mypy/seedloc/$$d; done
	cd build/mypy && ../../$(BIN)/mypy --config-file ../../pyproject.toml seedloc

test: $(VENV) typecheck
	$(BIN)/ruff check .
	$(BIN)/pytest -q

lint: $(VENV) typecheck
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .

bench: $(VENV)
	$(BIN)/python -m benchmarks.accuracy

clean:
	rm -rf $(VENV) build *.egg-info
