#!/usr/bin/env bash
# Sets up .venv with everything giga-orchestrate needs. Idempotent; quick when done already.
set -euo pipefail
cd "$(dirname "$0")/.."
VENV=.venv
PY=${PYTHON:-python3}

# Open3D links the system library libusb-1.0; install it when we are root, else say how.
if ! ldconfig -p 2>/dev/null | grep -q 'libusb-1.0.so.0'; then
  if [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null; then
    echo "[setup] installing system library libusb-1.0-0 (needed by Open3D)"
    apt-get install -y -q libusb-1.0-0 >/dev/null 2>&1 || { apt-get update -q >/dev/null && apt-get install -y -q libusb-1.0-0 >/dev/null; }
  else
    echo "[setup] Open3D needs the system library libusb-1.0. Install it, e.g.:" >&2
    echo "        sudo apt-get install libusb-1.0-0     (Debian/Ubuntu)" >&2
    echo "        sudo dnf install libusb1              (Fedora/RHEL)" >&2
    exit 1
  fi
fi

# Headless Chromium checks that the viewer's address opens the recording (the test skips without
# it); installed when we are root with apt, else left to the user.
if ! command -v chromium >/dev/null && [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null; then
  echo "[setup] installing chromium (the browser test of the viewer)"
  apt-get install -y -q chromium >/dev/null 2>&1 || { apt-get update -q >/dev/null && apt-get install -y -q chromium >/dev/null; } || echo "[setup] chromium not installed: its test will be skipped" >&2
fi

# CesiumJS (what `view --tiles` serves) and the Khronos glTF-Validator (what the tests check the
# tiles with) come from npm, pinned by web/package-lock.json; Node.js from apt when we are root.
if ! command -v npm >/dev/null && [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null; then
  echo "[setup] installing nodejs and npm (CesiumJS for view --tiles)"
  apt-get install -y -q nodejs npm >/dev/null 2>&1 || { apt-get update -q >/dev/null && apt-get install -y -q nodejs npm >/dev/null; } || echo "[setup] npm not installed: view --tiles and its tests need it" >&2
fi
if command -v npm >/dev/null; then
  if [ ! -f web/node_modules/.package-lock.json ] || ! cmp -s web/package-lock.json web/node_modules/.lock-installed; then
    echo "[setup] installing CesiumJS and the glTF validator (npm ci in web/)"
    (cd web && npm ci --no-audit --no-fund --loglevel=error >/dev/null) && cp web/package-lock.json web/node_modules/.lock-installed
  fi
else
  echo "[setup] npm not found: view --tiles needs CesiumJS (cd web && npm ci)" >&2
fi

if [ ! -x "$VENV/bin/python" ]; then
  echo "[setup] creating virtual environment in $VENV"
  "$PY" -m venv "$VENV"
  "$VENV/bin/pip" install -q --upgrade pip wheel setuptools
fi
if ! "$VENV/bin/python" -c "import torch" 2>/dev/null; then
  # Prefer the CPU build that lies on disk on the project machines; otherwise any torch.
  "$VENV/bin/pip" install -q "torch==2.13.0" 2>/dev/null || "$VENV/bin/pip" install -q torch
fi
echo "[setup] installing giga-orchestrate and its dependencies"
"$VENV/bin/pip" install -q -e ".[dev]"
echo "[setup] building the native CPU rasterizer"
"$VENV/bin/python" -m worker.render.native
touch "$VENV/.installed"
