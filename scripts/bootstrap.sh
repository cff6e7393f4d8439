#!/usr/bin/env bash
# One-step set-up on a fresh machine: a virtual environment in .venv with the CPU build of
# torch installed first (a bare "torch" requirement would pull a multi-GB CUDA build), then
# this project with its dev tools. Safe to run again; it only installs what is missing.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-python3}
if [ ! -x .venv/bin/python ]; then
    "$PY" -m venv .venv
fi
.venv/bin/python -m pip install -q --disable-pip-version-check --upgrade pip >/dev/null
.venv/bin/python -m pip install -q --disable-pip-version-check "torch==2.13.0"
.venv/bin/python -m pip install -q --disable-pip-version-check -e ".[dev]"
# MAVProxy for the interoperability test (tests/sim_vehicle/test_mavlink_mavproxy.py),
# without its GUI dependencies (opencv, vtk, shapely: hundreds of MB this project never
# opens); its console and the modules the test loads need only pymavlink and pyserial.
.venv/bin/python -m pip install -q --disable-pip-version-check --no-deps "MAVProxy==1.8.75"
# Chromium for the page tests (Playwright drives the system's browser; `playwright install`
# cannot download here). Debian's package; needs root, as CI runs this script.
command -v chromium >/dev/null || {
    apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq chromium >/dev/null
} || echo "bootstrap: Debian's chromium could not be installed; the page tests will skip" >&2
