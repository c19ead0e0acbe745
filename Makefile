# levstereo: one entry point. Every target runs `setup` first (idempotent, fast when nothing changed).
SHELL := /bin/bash
.DEFAULT_GOAL := help
ENV := . scripts/env.sh &&
# Tests talk DDS on loopback only, in a domain of their own.
TEST_ENV := ROS_DOMAIN_ID=$${ROS_DOMAIN_ID:-61} ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST
PYTEST_ARGS ?=

.PHONY: help setup test demo bench sample-bag clean

help:
	@echo "make demo   - set up, replay the sample bag through lidar_node -> fusion_node -> evaluator_node (bth vs none)"
	@echo "make test   - set up, run the whole test suite"
	@echo "make bench  - set up, run the benchmarks (levstereo bench)"
	@echo "make setup  - create .venv with the pinned dependencies and colcon-build the workspace into install/"

setup:
	@bash scripts/setup.sh

test: setup
	@$(ENV) $(TEST_ENV) python -m pytest $(PYTEST_ARGS)

demo: setup
	@$(ENV) bash scripts/demo.sh

bench: setup
	@$(ENV) python -m levstereo_core bench core hallucination backbones nodes

sample-bag: setup
	@$(ENV) bash scripts/make_sample_bag.sh

clean:
	rm -rf build install log .cache out
