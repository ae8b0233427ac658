#!/usr/bin/env bash
# Set up the virtual environment with the test extra and run the whole test suite on the CPU.
set -euo pipefail
cd "$(dirname "$0")/.."
HID_JAX_EXTRAS=test bash scripts/setup.sh
venv="${HID_JAX_VENV:-.venv}"
export JAX_PLATFORMS="${JAX_PLATFORMS:-cpu}"
# --durations: the 30 slowest tests in every log, so a suite growing toward CI's 90 minutes shows where
exec "$venv/bin/python" -m pytest -n 2 -q --durations=30 tests "$@"
