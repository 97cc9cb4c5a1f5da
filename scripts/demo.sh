#!/usr/bin/env bash
# make demo: the main job on the built-in simulated arm.
set -euo pipefail
cd "$(dirname "$0")/.."
# shellcheck source=env.sh
source scripts/env.sh
exec .venv/bin/physreflect demo "$@"
