#!/usr/bin/env bash
# Installs everything PickScan needs on a Debian machine with Python 3.11, idempotently:
# the system library open3d links against, a virtual environment at .venv in the repository
# root, and the package with its test extras. A second run with unchanged pyproject.toml and
# requirements.lock does nothing but check.
set -euo pipefail
cd "$(dirname "$0")/.."

if ! ldconfig -p 2>/dev/null | grep -q 'libusb-1.0.so.0'; then
    echo "installing system package libusb-1.0-0 (needed by open3d)"
    SUDO=""; [ "$(id -u)" -ne 0 ] && SUDO="sudo"
    $SUDO apt-get update -qq
    DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq libusb-1.0-0 >/dev/null
fi

PYTHON="${PYTHON:-python3.11}"
command -v "$PYTHON" >/dev/null || PYTHON=python3
"$PYTHON" -c 'import sys; assert sys.version_info[:2] == (3, 11), "PickScan needs Python 3.11, found " + sys.version' 

[ -x .venv/bin/python ] || "$PYTHON" -m venv .venv

stamp=.venv/.pickscan-installed
want="$(cat pyproject.toml requirements.lock | sha256sum | cut -d' ' -f1)"
if [ "$(cat "$stamp" 2>/dev/null)" != "$want" ]; then
    .venv/bin/python -m pip install -q --upgrade pip
    # requirements.lock holds the versions this project was last verified with; the
    # constraints make a fresh machine resolve to exactly them.
    .venv/bin/python -m pip install -q -c requirements.lock -e '.[test]'
    echo "$want" > "$stamp"
fi
