# Quick start:
#   make train   installs everything into .venv and trains ACPO through the ROS 2 graph
#                (acpo-stack: all nodes in one process; see TRAIN_ARGS)
#   make test    installs the test dependencies too and runs the test suite
SHELL := /bin/bash
PYTHON ?= python3
VENV ?= .venv
BIN := $(VENV)/bin
PIP := $(BIN)/python -m pip
TRAIN_RUN_DIR ?= runs/acpo-halfcheetah-s0
TRAIN_ARGS ?= --task SafetyHalfCheetahVelocity-v1 --algo acpo --steps 1000000 --num-envs 8 \
              --seed 0 --run-dir $(TRAIN_RUN_DIR)
PYTEST_ARGS ?=
# DDS stays on this host (LOCALHOST discovery) and on a per-run domain.
ROS_DOMAIN_ID ?= $(shell shuf -i 1-100 -n 1)

.PHONY: install system-deps test-deps train test lint format clean

install: system-deps $(VENV)/.installed

# Debian packages listed in apt-packages.txt (e.g. OSMesa for headless MuJoCo rendering).
# Installed only when missing, and only where we may (root, or skipped with a note).
system-deps:
	@missing=$$(for p in $$(grep -v '^#' apt-packages.txt); do \
		dpkg -s $$p >/dev/null 2>&1 || echo $$p; done); \
	if [ -n "$$missing" ]; then \
		if [ "$$(id -u)" = 0 ]; then \
			apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq $$missing; \
		else echo "system-deps: please install: $$missing"; fi; \
	fi

$(VENV)/.installed: requirements.txt requirements-ros.txt requirements-colcon.txt \
                    src/*/setup.py src/*/package.xml
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(PIP) install --quiet --upgrade pip
	$(PIP) install --quiet -r requirements.txt -r requirements-ros.txt
	$(PIP) install --quiet --no-deps --no-build-isolation \
		-e src/acpo_msgs_py -e src/safe_sim_bridge -e src/acpo_learner -e src/acpo_runtime
	# colcon pins setuptools<80, so it goes last (docs: ros2.md §1).
	$(PIP) install --quiet -r requirements-colcon.txt
	touch $@

test-deps: system-deps $(VENV)/.test-installed

$(VENV)/.test-installed: $(VENV)/.installed requirements-test.txt
	$(PIP) install --quiet -r requirements-test.txt
	touch $@

# A second `make train` continues the run (or, if it is complete, does nothing) instead of
# refusing to write into a run dir that holds a run.
train: install
	@resume=false; [ -e $(TRAIN_RUN_DIR)/checkpoints/latest.json ] && resume=true; \
	ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST ROS_DOMAIN_ID=$(ROS_DOMAIN_ID) \
		$(BIN)/acpo-stack $(TRAIN_ARGS) --resume $$resume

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
