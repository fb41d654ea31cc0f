#!/usr/bin/env bash
# Install everything citygeo needs into .venv, idempotently, on a fresh Debian machine.
# - libLLVM >= 16 for Mitsuba's LLVM (CPU) variant: Debian's libllvm19 where none is present
#   (with only LLVM 15, drjit aborts at its first JIT launch).
# - torch 2.13.0 first (the CPU build; a bare `torch` requirement would pull a CUDA build of several GB).
set -euo pipefail
cd "$(dirname "$0")/.."
VENV=${VENV:-.venv}
PYTHON=${PYTHON:-python3}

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

if [ ! -x "$VENV/bin/python" ]; then
  "$PYTHON" -m venv "$VENV"
fi
"$VENV/bin/python" -m pip install -q --upgrade pip 2>&1 | grep -v "is ignored" || true
if ! "$VENV/bin/python" -c "import torch" 2>/dev/null; then
  "$VENV/bin/pip" install -q "torch==2.13.0" 2>&1 | grep -v "is ignored" || true
fi
"$VENV/bin/pip" install -q -e ".[dev,scale]" 2>&1 | grep -v "is ignored" || true
"$VENV/bin/python" -c "import citygeo, render, learn, torch, mitsuba, osmium, manifold3d, zarr" \
  || { echo "setup: the environment is incomplete" >&2; exit 1; }
touch "$VENV/.installed"
