# Quick start:
#   make train   installs everything into .venv and trains ACPO (see TRAIN_ARGS)
#   make test    installs the test dependencies too and runs the test suite
SHELL := /bin/bash
PYTHON ?= python3
VENV ?= .venv
BIN := $(VENV)/bin
PIP := $(BIN)/python -m pip
TRAIN_ARGS ?= --task SafetyHalfCheetahVelocity-v1 --algo acpo --steps 1000000 --num-envs 8 \
              --seed 0 --run-dir runs/acpo-halfcheetah-s0
PYTEST_ARGS ?=

.PHONY: install test-deps train test lint format colcon-build clean

install: $(VENV)/.installed

$(VENV)/.installed: requirements.txt requirements-ros.txt requirements-colcon.txt \
                    src/*/setup.py src/*/package.xml
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(PIP) install --quiet --upgrade pip
	$(PIP) install --quiet -r requirements.txt -r requirements-ros.txt
	$(PIP) install --quiet --no-deps --no-build-isolation \
		-e src/acpo_msgs_py -e src/safe_sim_bridge -e src/acpo_learner
	# colcon pins setuptools<80, so it goes last (docs: ros2.md §1).
	$(PIP) install --quiet -r requirements-colcon.txt
	touch $@

test-deps: $(VENV)/.test-installed

$(VENV)/.test-installed: $(VENV)/.installed requirements-test.txt
	$(PIP) install --quiet -r requirements-test.txt
	touch $@

train: install
	$(BIN)/acpo-train $(TRAIN_ARGS)

test: test-deps
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .
	$(BIN)/python -m pytest $(PYTEST_ARGS)

lint: test-deps
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .

format: test-deps
	$(BIN)/ruff format .
	$(BIN)/ruff check --fix .

clean:
	rm -rf build install log .pytest_cache
