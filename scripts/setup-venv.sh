#!/usr/bin/env bash
# Create (or update) the Python virtualenv at the repository root for tests/pymavlink.
# Idempotent: reuses .venv and reinstalls only when requirements.txt changed.
#   scripts/setup-venv.sh && .venv/bin/python -m pytest tests/pymavlink
set -euo pipefail
cd "$(dirname "$0")/.."

req=tests/pymavlink/requirements.txt
stamp=.venv/.radiovis-requirements

if [ ! -x .venv/bin/python ]; then
    python3 -m venv .venv
fi
if [ -f "$stamp" ] && cmp -s "$req" "$stamp"; then
    echo "setup-venv: .venv is up to date ($req)"
    exit 0
fi
.venv/bin/python -m pip install --disable-pip-version-check -q -r "$req"
cp "$req" "$stamp"
echo "setup-venv: installed $req into .venv"
