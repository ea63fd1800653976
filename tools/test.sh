#!/usr/bin/env bash
# Install rfmpose with its test and docs tools, then run the default test suite (slow and GPU
# tests excluded; run them with `pytest -m slow` / `pytest -m gpu`). Extra arguments go to pytest.
set -euo pipefail
cd "$(dirname "$0")/.."
PYTHON=${PYTHON:-python3}
bash tools/setup.sh dev,docs
exec "$PYTHON" -m pytest "$@"
