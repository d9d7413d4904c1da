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
    # torch's CUDA build alone is 5.5 GB: fail now, with the reason, not halfway through pip.
    need_kb=$((8 * 1024 * 1024))
    free_kb=$(df -Pk "$(dirname "$VENV")" | awk 'NR == 2 {print $4}')
    if [ "${free_kb:-0}" -lt "$need_kb" ]; then
        echo "setup: the venv needs about 8 GB of disk; $(dirname "$VENV") has $((free_kb / 1024)) MB free" >&2
        exit 1
    fi
    "$PYTHON" -m venv "$VENV"
fi
"$VENV/bin/python" -m pip install -q -r requirements-dev.txt
"$VENV/bin/python" -m pip install -q --no-deps -e .
"$VENV/bin/python" -c 'import open3d, torch, rclpy, grasp_perception; print("set-up ok:", torch.__version__)'
