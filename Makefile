# cmm_ros: two commands on a fresh machine.
#   make demo   creates .venv, installs the stack, runs the main job: a recorded session,
#               a ball-plate calibration session, cmm calibrate and a verification session
#               on the same virtual machine (cmm demo)
#   make test   creates .venv if needed, runs the whole suite (lint, types, tests)
#   make test-fast  the fast tier while working (no subprocess, no slow test)
# Every ROS process stays on loopback (docs/security.md, network rule).
export ROS_AUTOMATIC_DISCOVERY_RANGE := LOCALHOST
export ROS_DOMAIN_ID ?= 77
# DDS sockets on 127.0.0.1 only (config/fastdds/loopback.xml, loaded by every executable);
# `make demo CMM_ROS_NETWORK=multi-host` lifts it (docs/security.md)
export CMM_ROS_NETWORK ?= loopback
export MPLBACKEND := Agg
# one BLAS thread: the stack's matrices are small, and OpenBLAS's threads on a busy 2-core
# machine spin on each other (a calibration's SVDs 2-13x slower; docs/performance.md)
export OPENBLAS_NUM_THREADS ?= 1
export PYTHONDONTWRITEBYTECODE := 1

PYTHON ?= $(shell command -v python3.11 || command -v python3)
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed
PYTEST_ARGS ?=
# the test targets do write bytecode (__pycache__/, git-ignored): pytest keeps its rewritten
# test modules there, and a second run collects in half the time (5 s CPU instead of 10 s)
PYTEST := PYTHONDONTWRITEBYTECODE= $(BIN)/python -m pytest

.PHONY: demo test test-fast venv lint bench clean colcon

$(STAMP): requirements-jazzy.txt requirements-test.txt setup.py setup.cfg package.xml \
		cmm_ros/nodes/registry.py
	@$(PYTHON) -c 'import sys; sys.exit(0 if sys.version_info[:2] == (3, 11) else "the ROS 2 Jazzy wheels need Python 3.11, found " + sys.version.split()[0])'
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -r requirements-test.txt
	$(BIN)/python -m pip install --quiet --no-deps --no-build-isolation -e .
	$(BIN)/python -c 'import rclpy, cmm_ros.core; print("cmm_ros installed with rclpy", rclpy.__file__)'
	@touch $@

venv: $(STAMP)

demo: $(STAMP)
	$(BIN)/cmm demo --overwrite

test: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/mypy cmm_ros
	$(PYTEST) $(PYTEST_ARGS)

# the fast tier: core, bag, wire and in-process node tests; no process is started
# (conftest.py marks tests by what they use and fails one that starts a process)
test-fast: $(STAMP)
	$(BIN)/ruff check .
	CMM_TEST_TIER=fast $(PYTEST) -m 'not slow and not multiprocess' $(PYTEST_ARGS)

lint: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/mypy cmm_ros

bench: $(STAMP)
	$(BIN)/cmm bench

colcon: $(STAMP)
	$(BIN)/colcon build --base-paths . --build-base build --install-base install
	@echo 'ROS tooling: ". ./env.sh" puts .venv and install/cmm_ros on AMENT_PREFIX_PATH'

clean:
	rm -rf build install log .pytest_cache .mypy_cache .ruff_cache
