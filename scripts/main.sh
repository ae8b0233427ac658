#!/usr/bin/env bash
# Set up the virtual environment and run the project's main job with its default config.
# Extra arguments go to the job (try --help).
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
venv="${HID_JAX_VENV:-.venv}"
exec "$venv/bin/python" -m benchmarks.env_throughput "$@"
