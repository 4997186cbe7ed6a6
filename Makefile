PY := .venv/bin/python
PIP := .venv/bin/pip

.PHONY: install test test-all lint run evaluate clean reproduce reproduce-quick

# uv installs the same versions as pip in about half the time (parallel downloads, measured
# on a clean checkout); pip does it where uv cannot be had.
UV_INSTALL = $(PIP) install -q uv && .venv/bin/uv pip install -q --python $(PY) --compile-bytecode
PIP_INSTALL = $(PIP) install -q --upgrade pip && $(PIP) install -q

.venv/.installed: pyproject.toml
	python3 -m venv .venv
	$(UV_INSTALL) -e ".[test]" || ($(PIP_INSTALL) -e ".[test]")
	touch $@

install: .venv/.installed

# ruff, and the one-way import rule between the packages (import-linter's layers contract).
lint: install
	.venv/bin/ruff check sc3jax tests experiments
	.venv/bin/lint-imports

# The fast suite (what CI runs), on both cores, a test file per worker (module fixtures are
# built once); `test-all` adds the tests marked slow.
test: lint
	$(PY) -m pytest -q -n 2 --dist loadfile

# The W&B extra too, so that the offline W&B logging test runs.
.venv/.installed-wandb: .venv/.installed
	$(UV_INSTALL) -e ".[test,wandb]" || ($(PIP_INSTALL) -e ".[test,wandb]")
	touch $@

test-all: lint .venv/.installed-wandb
	$(PY) -m pytest -q -n 2 --dist loadfile -m ""

# The main job: train the default allocator (APG preset best, B_max = 50 kHz, 4e6 env steps), then
# evaluate it next to every scheme on 1000 common-random-number episodes (replaces runs/main).
run: install
	.venv/bin/sc3jax train --seeds 1 --out runs/main --overwrite

evaluate: install
	.venv/bin/sc3jax evaluate --b-max 50000 --episodes 1000 --seed 0

# Every figure of model §5 (experiments/reproduce.py: one process, shared compilations):
# full budgets into runs/<figure>, or --quick smoke budgets into runs/quick/<figure>.
reproduce: install
	$(PY) -m experiments.reproduce

reproduce-quick: install
	$(PY) -m experiments.reproduce --quick

clean:
	rm -rf .venv build *.egg-info
