#!/usr/bin/env bash
# Install everything rfmpose needs on a fresh Debian/Ubuntu machine with Python >= 3.10:
# the system library open3d needs (libusb-1.0-0), the CPU build of torch 2.13.0 (installed
# explicitly first so that pip never pulls a multi-GB CUDA build), then rfmpose itself,
# editable, with the extras given as the first argument (default: dev).
#
#   bash tools/setup.sh            # package + test tools
#   bash tools/setup.sh dev,docs   # + the documentation tool chain
#   TORCH_SPEC="torch==2.13.0 --index-url ..." bash tools/setup.sh   # another torch build
set -euo pipefail
cd "$(dirname "$0")/.."
PYTHON=${PYTHON:-python3}
EXTRAS=${1:-dev}
TORCH_SPEC=${TORCH_SPEC:-torch==2.13.0}

if ! ldconfig -p 2>/dev/null | grep -q 'libusb-1.0.so.0'; then
  echo "[setup] installing libusb-1.0-0 (needed by open3d)"
  SUDO=""
  [ "$(id -u)" = 0 ] || SUDO="sudo"
  $SUDO apt-get update -qq
  DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq libusb-1.0-0 >/dev/null
fi

if ! "$PYTHON" -c "import torch, sys; sys.exit(0 if torch.__version__.split('+')[0] == '2.13.0' else 1)" 2>/dev/null; then
  echo "[setup] installing $TORCH_SPEC"
  # shellcheck disable=SC2086
  "$PYTHON" -m pip install -q $TORCH_SPEC
fi

echo "[setup] installing rfmpose[$EXTRAS]"
"$PYTHON" -m pip install -q --disable-pip-version-check -e ".[$EXTRAS]"

# The viewer's tests load its page in a real headless browser (tests/viewer/test_browser.py).
if [[ ",$EXTRAS," == *",dev,"* ]] && ! command -v chromium >/dev/null 2>&1; then
  echo "[setup] installing chromium (the headless browser of the viewer's tests)"
  SUDO=""
  [ "$(id -u)" = 0 ] || SUDO="sudo"
  $SUDO apt-get update -qq
  DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq chromium >/dev/null
fi
echo "[setup] done: $("$PYTHON" -c 'import rfmpose, torch; print("rfmpose", rfmpose.__version__, "torch", torch.__version__)')"
