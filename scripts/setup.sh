#!/usr/bin/env bash
# Install exactly the tested environment (requirements.lock) into .venv, idempotently, on a fresh Debian machine.
# - libLLVM >= 16 for Mitsuba's LLVM (CPU) variant: Debian's libllvm19 where none is present
#   (with only LLVM 15, drjit aborts at its first JIT launch).
# - uv (pinned in the lock) installs the lock's exact versions with --no-deps, then citygeo itself
#   editable; pip is the fallback where uv cannot be had. torch is the lock's CPU build.
set -euo pipefail
cd "$(dirname "$0")/.."
VENV=${VENV:-.venv}
PYTHON=${PYTHON:-python3}
LOCK=${LOCK:-requirements.lock}
VENV_LOCK=${LOCK%.lock}-venv.lock  # setuptools: pinned too, but pip freeze does not list it

have_llvm() {
  for f in /usr/lib/x86_64-linux-gnu/libLLVM*.so* /usr/lib/aarch64-linux-gnu/libLLVM*.so* /usr/lib/llvm-*/lib/libLLVM*.so*; do
    [ -e "$f" ] || continue
    v=$(basename "$f" | sed -E 's/^libLLVM-?([0-9]+).*/\1/')
    case "$v" in ''|*[!0-9]*) continue ;; esac
    [ "$v" -ge 16 ] && return 0
  done
  return 1
}
if ! have_llvm; then
  if [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null; then
    echo "setup: installing Debian's libllvm19 for Mitsuba's LLVM variant"
    apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq libllvm19 >/dev/null
  else
    echo "setup: warning: no libLLVM >= 16 found; install it (apt-get install libllvm19) or rendering" \
         "falls back to Mitsuba's slow scalar variant" >&2
  fi
fi

[ -x "$VENV/bin/python" ] || "$PYTHON" -m venv "$VENV"
# shellcheck source=scripts/uv_sources.sh
source scripts/uv_sources.sh
uv_pin=$(grep -iE '^uv==' "$LOCK" || true)
if [ -n "$uv_pin" ] && "$VENV/bin/python" -m pip install -q "$uv_pin" 2>/dev/null; then
  echo "setup: installing $LOCK with $uv_pin"
  "$VENV/bin/uv" pip install -q --python "$VENV/bin/python" "${UV_LINK_ARGS[@]}" --no-deps -r "$LOCK" -r "$VENV_LOCK"
  "$VENV/bin/uv" pip install -q --python "$VENV/bin/python" --no-deps --no-build-isolation -e .
  "$VENV/bin/uv" pip check --python "$VENV/bin/python" >/dev/null \
    || { "$VENV/bin/uv" pip check --python "$VENV/bin/python"; echo "setup: $LOCK is inconsistent" >&2; exit 1; }
else
  echo "setup: uv unavailable; installing $LOCK with pip"
  "$VENV/bin/python" -m pip install -q --no-deps -r "$LOCK" -r "$VENV_LOCK"
  "$VENV/bin/python" -m pip install -q --no-deps --no-build-isolation -e . 2>/dev/null \
    || "$VENV/bin/python" -m pip install -q --no-deps -e .
  "$VENV/bin/python" -m pip check
fi
"$VENV/bin/python" -c "import citygeo, render, learn, torch, mitsuba, osmium, manifold3d, zarr" \
  || { echo "setup: the environment is incomplete" >&2; exit 1; }
touch "$VENV/.installed"
