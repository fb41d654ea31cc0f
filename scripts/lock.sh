#!/usr/bin/env bash
# Regenerate requirements.lock from pyproject.toml's ranges (all extras), with uv's resolver.
# torch is held at the CPU build named below; `make test-latest` is how a newer one is tried.
# setuptools goes to requirements-venv.lock instead: pip freeze does not list it on Python < 3.12, so
# requirements.lock stays equal to `pip freeze --exclude-editable`, while set-up still pins it (torch needs
# a newer one than the venv's own).
set -euo pipefail
cd "$(dirname "$0")/.."
PYTHON=${PYTHON:-python3}
TORCH=${TORCH:-torch==2.13.0+cpu}
OUT=${OUT:-requirements.lock}
tmp=$(mktemp -d); trap 'rm -rf "$tmp"' EXIT
"$PYTHON" -m venv "$tmp/venv" && "$tmp/venv/bin/python" -m pip install -q uv 2>&1 | grep -v "is ignored" || true
source scripts/uv_sources.sh
echo "$TORCH" > "$tmp/override.txt"
# Plain name==version lines only, no comments: the lock equals `pip freeze --exclude-editable` of .venv.
"$tmp/venv/bin/uv" pip compile pyproject.toml --all-extras --python-version 3.11 --no-annotate --no-header \
    "${UV_LINK_ARGS[@]}" --override "$tmp/override.txt" --quiet > "$tmp/all"
grep -viE '^setuptools==' "$tmp/all" > "$tmp/lock"
grep -iE '^setuptools==' "$tmp/all" > "$tmp/venv.lock" || true
mv "$tmp/lock" "$OUT"
mv "$tmp/venv.lock" "${OUT%.lock}-venv.lock"
echo "lock: wrote $OUT ($(wc -l < "$OUT") distributions)"
