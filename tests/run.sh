#!/usr/bin/env bash
# The test command from the README: installs the Python packages the interop tests drive
# (official mcap / grpcio clients), then runs the whole Rust test suite.
set -euo pipefail
cd "$(dirname "$0")/.."
python3 -m pip install --quiet --disable-pip-version-check -r tests/interop/requirements.txt
cargo test --locked "$@"
