#!/usr/bin/env bash
# Idempotent set-up: system library for open3d, then .venv with the pinned stack.
# Re-runs only when pyproject.toml or constraints.txt changed.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-python3}

if ! ldconfig -p 2>/dev/null | grep -q libusb-1.0; then
  echo "[setup] installing libusb-1.0-0 (open3d needs it)"
  SUDO=""; [ "$(id -u)" = 0 ] || SUDO="sudo"
  $SUDO apt-get update -qq && $SUDO apt-get install -y -qq libusb-1.0-0 >/dev/null
fi

stamp_want=$(cat pyproject.toml constraints.txt | sha256sum | cut -c1-16)
if [ -x .venv/bin/python ] && [ "$(cat .setup-stamp 2>/dev/null)" = "$stamp_want" ]; then
  exit 0
fi
echo "[setup] creating .venv and installing siren-ns (first run takes a few minutes)"
[ -x .venv/bin/python ] || "$PY" -m venv .venv
log=.venv/setup.log
if ! { .venv/bin/python -m pip install --upgrade pip && .venv/bin/python -m pip install -c constraints.txt -e ".[dev,clip]"; } >"$log" 2>&1; then
  tail -40 "$log"
  echo "[setup] failed; the whole pip log is in $log" >&2
  exit 1
fi
echo "$stamp_want" > .setup-stamp
echo "[setup] done"
