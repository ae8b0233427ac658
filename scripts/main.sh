#!/usr/bin/env bash
# Set up the virtual environment and run the project's main job, python -m experiments.fetch_slide
# (FetchSlide, the paper's Table 1 column), with its default config: --preset quick on a CPU-only
# machine (minutes, a progress display), --preset gpu on a GPU (1.28M env steps x 3 seeds, 1,024 envs).
# Extra arguments go to the job (try --help).
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
venv="${HID_JAX_VENV:-.venv}"
exec "$venv/bin/python" -m experiments.fetch_slide "$@"
