# Two commands for users: `make demo` and `make test`. Both set everything up first.
SHELL := /bin/bash
.DEFAULT_GOAL := help
VENV := .venv

.PHONY: help setup demo test lint typecheck unit readme clean

help:
	@echo "make demo   - set up and run the main job on the simulated arm"
	@echo "make test   - set up and run lint, type check and the whole test suite"
	@echo "make setup  - only set up (.venv, pinned packages, msg_defs build, editable install)"
	@echo "make readme - regenerate README.md's results table and status figures from the committed reports"

setup:
	@bash scripts/setup.sh

demo: setup
	@bash scripts/demo.sh

test: setup
	@bash scripts/test.sh

lint: setup
	@source scripts/env.sh && $(VENV)/bin/ruff check physreflect_ros test

typecheck: setup
	@source scripts/env.sh && $(VENV)/bin/mypy

# standard library only: needs no setup
readme:
	@python3 scripts/readme_tables.py
	@python3 scripts/readme_tables.py --readme docs/camera.md

clean:
	rm -rf build .pytest_cache .mypy_cache .ruff_cache
