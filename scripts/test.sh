#!/usr/bin/env bash
# Set up (apt, venv, pip) and run the whole test suite headless. Extra args go to pytest.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
source scripts/env.sh
exec .venv/bin/python -m pytest "$@"
