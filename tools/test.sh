#!/usr/bin/env bash
# Install rfmpose with its test and docs tools, then run the test suite with the end-to-end tests
# (`e2e`: DDP, demo, resume, plugins, wheel, docs build) and without the slow and GPU ones (run
# them with `pytest -m slow` / `pytest -m gpu`). A plain `pytest` also leaves out `e2e`. Extra
# arguments go to pytest.
set -euo pipefail
cd "$(dirname "$0")/.."
PYTHON=${PYTHON:-python3}
bash tools/setup.sh dev,docs
exec "$PYTHON" -m pytest -m 'not slow and not gpu' "$@"
