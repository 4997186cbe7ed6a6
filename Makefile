PY := .venv/bin/python
PIP := .venv/bin/pip

.PHONY: install test test-all lint run evaluate clean

.venv/.installed: pyproject.toml
	python3 -m venv .venv
	$(PIP) install -q --upgrade pip
	$(PIP) install -q -e ".[test]"
	touch $@

install: .venv/.installed

test: install
	$(PY) -m pytest -q

test-all: install
	$(PY) -m pytest -q -m ""

lint: install
	.venv/bin/ruff check sc3jax tests experiments

# The main job: train the PPO allocator on the paper default (B_max = 50 kHz, 4e5 steps),
# then evaluate it next to every baseline on 1000 common-random-number episodes.
run: install
	.venv/bin/sc3jax train --preset tuned --seeds 1 --out runs/main

evaluate: install
	.venv/bin/sc3jax evaluate --b-max 50000 --episodes 1000 --seed 0

.PHONY: reproduce reproduce-quick

# Every figure of SPEC §5 (experiments/reproduce.py: one process, shared compilations):
# full budgets into runs/<figure>, or --quick smoke budgets into runs/quick/<figure>.
reproduce: install
	$(PY) -m experiments.reproduce

reproduce-quick: install
	$(PY) -m experiments.reproduce --quick

clean:
	rm -rf .venv build *.egg-info
