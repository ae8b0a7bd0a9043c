#!/usr/bin/env bash
# Creates .venv and installs econsg into it on a fresh machine (CPU torch first, see README).
set -euo pipefail
cd "$(dirname "$0")/.."
PYTHON=${PYTHON:-python3}
if [ ! -x .venv/bin/python ]; then
  echo "creating .venv with $($PYTHON --version)"
  "$PYTHON" -m venv .venv
fi
# The CPU build of torch lies on this machine's disk; installing it first means the project's own
# torch range installs nothing more (a bare `torch` would pull a multi-GB CUDA build).
if ! .venv/bin/python -c "import torch" 2>/dev/null; then
  .venv/bin/pip install -q torch==2.13.0
fi
# compat mode: a .pth puts the project root on sys.path, so every top-level package imports
.venv/bin/pip install -q -e '.[test]' --config-settings editable_mode=compat
# open3d-cpu needs Debian's libusb at import time
if ! .venv/bin/python -c "import open3d" 2>/dev/null; then
  if command -v apt-get >/dev/null && [ "$(id -u)" = 0 ]; then
    echo "installing Debian's libusb-1.0-0 (open3d needs it)"
    (apt-get update -qq || true) >/dev/null
    DEBIAN_FRONTEND=noninteractive apt-get install -y -qq libusb-1.0-0 >/dev/null
  else
    echo "open3d cannot import: install libusb-1.0-0 (sudo apt-get install libusb-1.0-0)" >&2
    exit 1
  fi
fi
.venv/bin/python -c "import open3d, pycolmap, zarr, torch; print('environment ready: torch', torch.__version__)"
