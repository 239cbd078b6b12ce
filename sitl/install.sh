#!/usr/bin/env bash
# Installs the Python packages the tests use, once: the simulated vehicles' own (pymavlink,
# numpy, pytest) and, without their dependency trees, MAVProxy (headless) and MAVSDK.
set -euo pipefail
cd "$(dirname "$0")"
python3 -m pip install --quiet --disable-pip-version-check -r requirements.txt
python3 -m pip install --quiet --disable-pip-version-check --no-deps -r requirements-e2e.txt
