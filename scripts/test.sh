#!/usr/bin/env bash
# The README's test command: install the package with its test extra, then run every Rust and
# Python test. Rust tests use the release profile so they share compiled dependencies with the wheel.
set -euo pipefail
cd "$(dirname "$0")/.."
python3 -m pip install --quiet --disable-pip-version-check ".[test]"
cargo test --release --workspace --exclude cvrepair-py
python3 -m pytest -q
