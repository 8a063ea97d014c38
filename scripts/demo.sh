#!/usr/bin/env bash
# Set up (first run only) and run the demo, offline. Extra arguments go to the demo (--help lists them).
set -euo pipefail
cd "$(dirname "$0")/.."
./scripts/setup.sh
exec .venv/bin/python -m siren_ns.demo "$@"
