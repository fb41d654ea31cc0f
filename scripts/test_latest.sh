#!/usr/bin/env bash
# The newest versions pyproject.toml's ranges allow, in a separate venv (.venv-latest), then the test suite.
# How a maintainer finds the next break before users do; not part of .ci/run. torch stays the CPU build
# (a plain range would pull a CUDA build of several GB).
set -euo pipefail
cd "$(dirname "$0")/.."
PYTHON=${PYTHON:-python3}
VENV=${VENV:-.venv-latest}
TORCH=${TORCH:-torch==2.13.0}
rm -rf "$VENV"
"$PYTHON" -m venv "$VENV"
"$VENV/bin/python" -m pip install -q --upgrade pip 2>&1 | grep -v "is ignored" || true
"$VENV/bin/python" -m pip install -q "$TORCH" 2>&1 | grep -v "is ignored" || true
echo "$TORCH" > "$VENV/torch-constraint.txt"  # the upgrade below must not swap in a newer (CUDA) torch
"$VENV/bin/python" -m pip install -q --upgrade --upgrade-strategy eager -c "$VENV/torch-constraint.txt" -e ".[dev,scale]" \
  2>&1 | grep -v "is ignored" || true
"$VENV/bin/python" -m pip freeze --exclude-editable > "$VENV/freeze.txt"
echo "test-latest: $(wc -l < "$VENV/freeze.txt") distributions; differences from requirements.lock:"
diff <(tr 'A-Z_' 'a-z-' < requirements.lock | sort) <(tr 'A-Z_' 'a-z-' < "$VENV/freeze.txt" | sort) || true
"$VENV/bin/python" -m pytest -q "$@"
