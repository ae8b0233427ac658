#!/usr/bin/env bash
# Create (or reuse) the project's virtual environment and install hid-jax into it.
#   HID_JAX_VENV   where the venv lives (default: .venv in the repository)
#   HID_JAX_EXTRAS pip extras to install (default: none; "test" for the test suite, "cuda" for GPUs)
set -euo pipefail
cd "$(dirname "$0")/.."
venv="${HID_JAX_VENV:-.venv}"
extras="${HID_JAX_EXTRAS:-}"
if [ ! -x "$venv/bin/python" ]; then
  python3 -m venv "$venv"
  "$venv/bin/python" -m pip install -q --upgrade pip
fi
spec="."
[ -n "$extras" ] && spec=".[$extras]"
"$venv/bin/python" -m pip install -q -e "$spec"
