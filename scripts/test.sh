#!/usr/bin/env bash
# make test: lint, type check of the core, then the whole pytest suite (units, bags, multi-process graph).
set -euo pipefail
cd "$(dirname "$0")/.."
# shellcheck source=env.sh
source scripts/env.sh
# each test run gets its own DDS domain; the tests pick their own sub-domains from it where they need more
echo "[test] ROS_DOMAIN_ID=$ROS_DOMAIN_ID ROS_AUTOMATIC_DISCOVERY_RANGE=$ROS_AUTOMATIC_DISCOVERY_RANGE"
echo "[test] ruff"
.venv/bin/ruff check physreflect_ros test launch setup.py scripts/readme_tables.py
echo "[test] mypy (core, bag, sim)"
.venv/bin/mypy
echo "[test] pytest"
.venv/bin/python -m pytest "$@"
