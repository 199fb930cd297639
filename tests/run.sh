#!/usr/bin/env bash
# The test command from the README: installs the Python packages the interop tests drive
# (official mcap / grpcio clients, the Python client package and pytest), then runs the whole
# Rust test suite (which runs the Python client's pytest suite too).
set -euo pipefail
cd "$(dirname "$0")/.."
python3 -m pip install --quiet --disable-pip-version-check -r tests/interop/requirements.txt
# The client package installs (its tests import the in-tree copy).
python3 -m pip install --quiet --disable-pip-version-check --no-deps ./clients/python
cargo test --locked "$@"
