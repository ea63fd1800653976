#!/usr/bin/env bash
# The quick start's main job: install, then train RFM-Pose on the embedded synthetic world
# (generated on first use) and evaluate it, printing the table and where everything went.
set -euo pipefail
cd "$(dirname "$0")/.."
PYTHON=${PYTHON:-python3}
bash tools/setup.sh dev
exec "$PYTHON" -m rfmpose.demo "$@"
