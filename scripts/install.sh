#!/usr/bin/env bash
# Installs everything PickScan needs on a Debian machine with Python 3.11, idempotently: the system
# libraries open3d links against, a virtual environment at .venv in the repository root, and the
# package with its test extras at the versions of requirements.lock. A second run with unchanged
# pyproject.toml and requirements.lock only checks.
set -euo pipefail
cd "$(dirname "$0")/.."

# shared library -> Debian package providing it (open3d 0.20 needs all of these at import time)
declare -A SYSTEM_LIBS=(
    [libusb-1.0.so.0]=libusb-1.0-0
    [libGL.so.1]=libgl1
    [libEGL.so.1]=libegl1
    [libX11.so.6]=libx11-6
    [libudev.so.1]=libudev1
)
missing=()
for lib in "${!SYSTEM_LIBS[@]}"; do
    ldconfig -p 2>/dev/null | grep -q "$lib" || missing+=("${SYSTEM_LIBS[$lib]}")
done
if [ ${#missing[@]} -gt 0 ]; then
    echo "installing system packages: ${missing[*]}"
    SUDO=""; [ "$(id -u)" -ne 0 ] && SUDO="sudo"
    $SUDO apt-get update -qq
    DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq --no-install-recommends "${missing[@]}" >/dev/null
fi

PYTHON="${PYTHON:-python3.11}"
command -v "$PYTHON" >/dev/null || PYTHON=python3
"$PYTHON" -c 'import sys; assert sys.version_info[:2] == (3, 11), "PickScan needs Python 3.11, found " + sys.version'

[ -x .venv/bin/python ] || "$PYTHON" -m venv .venv

stamp=.venv/.pickscan-installed
want="$(cat pyproject.toml requirements.lock | sha256sum | cut -d' ' -f1)"
if [ "$(cat "$stamp" 2>/dev/null)" != "$want" ]; then
    echo "installing PickScan and its dependencies into .venv (log: .venv/install.log)"
    # requirements.lock holds the versions this project was last verified with; as constraints they make
    # a fresh machine resolve to exactly them (torch 2.13.0+cpu is the CPU build on this machine's disk).
    if ! { .venv/bin/python -m pip install --upgrade pip \
           && .venv/bin/python -m pip install -c requirements.lock -e '.[test]'; } > .venv/install.log 2>&1; then
        tail -n 30 .venv/install.log
        echo "install failed; full log in .venv/install.log" >&2
        exit 1
    fi
    echo "$want" > "$stamp"
fi

# The package's own bytecode, compiled now (only files changed since the last run): where the environment sets
# PYTHONDONTWRITEBYTECODE, as this machine's does, every command would otherwise compile flows/, storage/ and
# pickscan_tasks/ from source again, 0.3-0.4 s of each command's start (and of each worker server's).
.venv/bin/python -m compileall -q flows storage pickscan_tasks >/dev/null
