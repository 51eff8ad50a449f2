#!/usr/bin/env bash
# One-time (idempotent) set-up on a Debian machine with Python 3.11:
# system packages (when root and missing), the virtual environment, the project.
set -euo pipefail
cd "$(dirname "$0")/.."

PY=${PYTHON:-python3}
VENV=${VENV:-.venv}

# System packages: EGL/Mesa for headless rendering of the simulated rig,
# socat for pseudo-terminal pairs in the device tests, chromium for the dashboard's browser test.
APT_PACKAGES=(libegl1 libegl-mesa0 libgl1-mesa-dri libgbm1 libglib2.0-0 socat chromium)
missing=()
for p in "${APT_PACKAGES[@]}"; do
    dpkg-query -W -f='${Status}' "$p" 2>/dev/null | grep -q "install ok installed" || missing+=("$p")
done
if [ ${#missing[@]} -gt 0 ]; then
    if [ "$(id -u)" = 0 ]; then
        echo "setup: installing system packages: ${missing[*]}"
        export DEBIAN_FRONTEND=noninteractive
        apt-get update -qq
        apt-get install -y -qq --no-install-recommends "${missing[@]}"
    else
        echo "setup: missing system packages (run as root to install): ${missing[*]}" >&2
    fi
fi

if [ ! -x "$VENV/bin/python" ]; then
    "$PY" -m venv "$VENV"
fi
# Installed once per version of this script and of pyproject.toml: later runs (every `make test`)
# only compare the stamp.
stamp="$VENV/.installed-$(cat pyproject.toml scripts/setup.sh | sha1sum | cut -c1-12)"
if [ ! -f "$stamp" ]; then
    pip=("$VENV/bin/python" -m pip)
    "${pip[@]}" install -q --upgrade pip
    # opencv-contrib-python-headless (a dependency) and the plain builds all install `cv2`: remove
    # the plain ones, and with them a contrib build that shared its files (reinstalled below).
    for plain in opencv-python-headless opencv-python; do
        if "${pip[@]}" show -q "$plain" >/dev/null 2>&1; then
            echo "setup: removing $plain (replaced by opencv-contrib-python-headless)"
            "${pip[@]}" uninstall -y -q "$plain" opencv-contrib-python-headless
        fi
    done
    # The `train` extra's torch==2.13.0 is the CPU build whose wheel lies on this machine's disk
    # (pip's find-links); naming it here keeps pip from taking another build of 2.13.0 (CUDA, GBs).
    "${pip[@]}" install -q "torch==2.13.0+cpu" || {
        echo "setup: torch 2.13.0+cpu (the CPU wheel) is not available to pip" >&2
        exit 1
    }
    "${pip[@]}" install -q -e ".[test,train]"
    # usd-core (a dependency) must bring the ARKit compliance checker the USDZ export is tested with
    "$VENV/bin/python" -c "from pxr import UsdUtils; UsdUtils.ComplianceChecker" || {
        echo "setup: usd-core has no UsdUtils.ComplianceChecker (pyproject.toml pins usd-core==26.5)" >&2
        exit 1
    }
    rm -f "$VENV"/.installed-*
    touch "$stamp"
fi
