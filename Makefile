# IDC stack: two commands do everything on a fresh machine (`make help` lists every target).
#   make demo   creates .venv if needed, installs the pinned dependencies, runs the main job
#   make test   same set-up, then the whole test suite
SHELL := /bin/bash
VENV ?= .venv
PY := $(VENV)/bin/python
PYTHON ?= $(shell command -v python3.11 || command -v python3.12 || echo python3)
STAMP := $(VENV)/.installed
DEMO_OUT ?= demo_out
PYTEST_ARGS ?=

# DDS stays on this host, on a domain of our own.
export ROS_AUTOMATIC_DISCOVERY_RANGE := LOCALHOST
export ROS_DOMAIN_ID ?= 73
export PYTHONDONTWRITEBYTECODE := 1
export MPLBACKEND := Agg

.PHONY: help demo test lint venv bench results clean

# `make help` prints every target line that carries a `## description`.
help: ## list the targets
	@awk -F':.*## ' '/^[a-z][a-zA-Z_-]*:.*## /{printf "  make %-8s %s\n", $$1, $$2}' $(firstword $(MAKEFILE_LIST))

venv: $(STAMP) ## create .venv (Python 3.11/3.12), install requirements/*.txt (pinned) and the four packages

# requirements.txt aggregates requirements/{car,training,dev}.txt (+ ros-pypi.txt): any of them changed re-installs.
REQUIREMENTS := requirements.txt $(wildcard requirements/*.txt)
$(STAMP): $(REQUIREMENTS) idc_planning/setup.py idc_control/setup.py idc_bridge/setup.py idc_training/pyproject.toml
	@if [ ! -x $(PY) ]; then \
	  $(PYTHON) -c 'import sys; assert sys.version_info[:2] in ((3, 11), (3, 12)), "need Python 3.11 or 3.12, got " + sys.version' && \
	  $(PYTHON) -m venv $(VENV); fi
	$(PY) -m pip install --quiet --disable-pip-version-check -r requirements.txt
	$(PY) -m pip install --quiet --disable-pip-version-check --no-deps --no-build-isolation \
	  -e idc_planning -e idc_control -e idc_bridge -e idc_training
	@touch $@

# The main job on the embedded default: planner, tracker, bridge (SUMO + CAN) and vehicle_sim as ROS 2
# nodes, one process each, drive one left turn through SUMO traffic, faster than real time: summary.json,
# plots, animation, and the recording (recording/drive.mcap + can.blf; python -m idc_bridge.replay replays it).
demo: $(STAMP) ## candidate paths + one left turn through SUMO with all ROS 2 nodes, into DEMO_OUT (demo_out/)
	$(PY) -m idc_planning show --task all --png $(DEMO_OUT)/candidates.png
	$(PY) -m idc_bridge.closed_loop --task left --out $(DEMO_OUT) --record

test: $(STAMP) lint ## lint, then the whole test suite (DDS on localhost, ROS_DOMAIN_ID=73; PYTEST_ARGS=...)
	$(PY) -m pytest $(PYTEST_ARGS)

# Static checks (settings in pyproject.toml): ruff (lint, format) on every package and the tests, mypy on the functional cores.
lint: $(STAMP) ## ruff (lint, format check) on all code and tests, mypy on the cores of idc_planning and idc_control
	$(PY) -m ruff check idc_planning idc_control idc_bridge idc_training tests
	$(PY) -m ruff format --check idc_planning idc_control idc_bridge idc_training tests
	$(PY) -m mypy idc_planning/idc_planning idc_control/idc_control

# Speed goals are measured here, never by timed tests: path queries, GEP iterations and environment
# steps, tracker cycle vs Ipopt MPC vs ROS latency/jitter. Numbers are printed and written as JSON.
bench: $(STAMP) ## path queries, GEP iteration, tracker vs MPC vs ROS latency; JSON into DEMO_OUT (demo_out/)
	$(PY) -m idc_planning bench --json $(DEMO_OUT)/bench_paths.json
	$(PY) -m idc_training bench --json $(DEMO_OUT)/bench_training.json
	$(PY) -m idc_control.bench --json $(DEMO_OUT)/bench_tracker.json

# The paper's experiments into DEMO_OUT/results/, then docs/RESULTS.md (+ docs/results/*.png) from them:
# Exp. 1 IDC vs MPC on one episode, Exp. 2 Table IV per controller, robustness to Table V noise levels,
# Exp. 3 distributed control (one trained ego per route in the same traffic). Counts: e.g.
# make results RESULTS_EPISODES=10
RESULTS_EPISODES ?= 100
RESULTS_MPC_EPISODES ?= 10
RESULTS_RULE_EPISODES ?= 100
RESULTS_NOISE_EPISODES ?= 20
RESULTS_EXP3_EPISODES ?= 20
# The noise study needs a policy that passes at level 0: the left turn (the paper's) does.
RESULTS_NOISE_TASK ?= left
RESULTS_WORKERS ?= 2
RESULTS_CONTROLLERS ?= idc,mpc,rule,sac
RESULTS_SEED ?= 0
RESULTS_DIR := $(DEMO_OUT)/results
EXPERIMENT := $(PY) -m idc_training experiment
results: $(STAMP) ## the paper's experiments into DEMO_OUT/results/, then docs/RESULTS.md
	$(EXPERIMENT) exp1 --task left --seed $(RESULTS_SEED) --out $(RESULTS_DIR)/exp1
	$(EXPERIMENT) exp2 --episodes $(RESULTS_EPISODES) --mpc-episodes $(RESULTS_MPC_EPISODES) \
	  --rule-episodes $(RESULTS_RULE_EPISODES) \
	  --controllers $(RESULTS_CONTROLLERS) --tasks left,straight,right --seed $(RESULTS_SEED) \
	  --workers $(RESULTS_WORKERS) --out $(RESULTS_DIR)/exp2
	$(EXPERIMENT) noise --task $(RESULTS_NOISE_TASK) --episodes $(RESULTS_NOISE_EPISODES) --levels 0-6 --seed $(RESULTS_SEED) \
	  --workers $(RESULTS_WORKERS) --out $(RESULTS_DIR)/noise
	$(EXPERIMENT) exp3 --episodes $(RESULTS_EXP3_EPISODES) --seed $(RESULTS_SEED) --out $(RESULTS_DIR)/exp3
	$(EXPERIMENT) report --results $(RESULTS_DIR) --out docs/RESULTS.md

clean: ## remove .venv, DEMO_OUT and the colcon and pytest outputs
	rm -rf $(VENV) $(DEMO_OUT) build install log .pytest_cache
