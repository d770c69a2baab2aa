#!/usr/bin/env bash
# Set up (apt, venv, pip) and run the demo: simulate the built-in medium data set, calibrate,
# write corrected strips, QC rasters and the PDF report. Output folder: $1 (default demo_out).
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
source scripts/env.sh
exec .venv/bin/python -m plugin.cli demo --out "${1:-demo_out}"
