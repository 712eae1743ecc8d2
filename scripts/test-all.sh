#!/usr/bin/env bash
# Every test: the Rust workspace (unit, property, integration, loopback service tests) and the
# pymavlink-driven tests. Installs what they need (the Python venv from
# tests/pymavlink/requirements.txt) on a fresh machine. Run from anywhere.
set -euo pipefail
cd "$(dirname "$0")/.."
cargo test --workspace --release
cargo build --release --workspace --bins --examples
scripts/setup-venv.sh
.venv/bin/python -m pytest -p no:cacheprovider tests/pymavlink
