#!/usr/bin/env bash
# Create the venv and install grasp_perception with its pinned dependencies.
# Usage: scripts/setup.sh [PYTHON] [VENV]
set -euo pipefail
PYTHON=${1:-python3.11}
VENV=${2:-.venv}

# open3d needs libusb-1.0 at import time; Debian/Ubuntu ship it as libusb-1.0-0.
if ! ldconfig -p 2>/dev/null | grep -q 'libusb-1.0.so.0'; then
    SUDO=''
    [ "$(id -u)" -eq 0 ] || SUDO='sudo'
    $SUDO apt-get update -qq
    DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq libusb-1.0-0
fi

if [ ! -x "$VENV/bin/python" ]; then
    "$PYTHON" -m venv "$VENV"
fi
"$VENV/bin/python" -m pip install -q -r requirements-dev.txt
"$VENV/bin/python" -m pip install -q --no-deps -e .
"$VENV/bin/python" -c 'import open3d, torch, rclpy, grasp_perception; print("set-up ok:", torch.__version__)'
