"""Choosing and loading the Mitsuba variant, safely.

Order of preference when no variant is requested:

1. ``cuda_ad_rgb`` where a CUDA driver is present and Dr.Jit's CUDA backend starts;
2. ``llvm_ad_rgb`` on the CPU, where a working libLLVM (version >= ``LLVM_MIN``) is installed;
3. ``scalar_rgb`` as the last resort, with a warning that says why and how to fix it (it renders one
   view at a time through Mitsuba's C++ integrator and is some 50x slower).

**libLLVM.** Dr.Jit's CPU backend loads libLLVM at run time. With Debian's default LLVM 15 the first JIT
launch dies with ``LLVM ERROR: Cannot select: fminimum`` - a process abort that cannot be caught. So the
library is found *before* Dr.Jit is imported: ``DRJIT_LIBLLVM_PATH`` if set and new enough, else the
newest ``libLLVM`` of version >= ``LLVM_MIN`` among ``ldconfig -p`` and the usual folders
(``/usr/lib/x86_64-linux-gnu``, ``/usr/lib/llvm-*/lib``, ...), and ``DRJIT_LIBLLVM_PATH`` is set to it.
Where only older ones exist the LLVM variants are not loaded at all. The fix on Debian/Ubuntu is
``apt-get install libllvm19``.
"""

from __future__ import annotations

import contextlib
import ctypes.util
import glob
import os
import re
import subprocess
import sys
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from citygeo.errors import CityGeoError
from render.threads import configure as configure_threads

LLVM_MIN = 16
LLVM_FIX = "apt-get install libllvm19 (Debian/Ubuntu), or point DRJIT_LIBLLVM_PATH at a libLLVM >= 16"
AUTO_ORDER = ("cuda_ad_rgb", "llvm_ad_rgb", "scalar_rgb")
LIB_DIRS = ("/usr/lib/x86_64-linux-gnu", "/usr/lib/aarch64-linux-gnu", "/usr/lib64", "/usr/lib",
            "/usr/local/lib", "/usr/lib/llvm-*/lib", "/usr/local/opt/llvm/lib", "/opt/homebrew/opt/llvm/lib")


class VariantWarning(UserWarning):
    """The renderer fell back to a slower variant."""


@dataclass
class VariantInfo:
    """The variant in use and how it was chosen."""

    name: str
    requested: str | None
    libllvm: str | None = None
    notes: list[str] = field(default_factory=list)

    @property
    def jit(self) -> bool:
        return not self.name.startswith("scalar")

    def as_dict(self) -> dict[str, Any]:
        return {"name": self.name, "requested": self.requested, "libllvm": self.libllvm, "notes": self.notes}


_ACTIVE: VariantInfo | None = None


def llvm_version(path: str | Path) -> int | None:
    """Major version of a libLLVM file from its name (``libLLVM.so.19.1``, ``libLLVM-15.so.1``, ...)."""
    p = Path(path)
    names = [p.name]
    with contextlib.suppress(OSError):
        names.append(p.resolve().name)
    for name in names:
        m = re.match(r"libLLVM(?:-(\d+)|\.so\.(\d+)|\.(\d+)\.dylib)", name)
        if m:
            return int(next(g for g in m.groups() if g))
    m = re.search(r"llvm-(\d+)", str(p))
    return int(m.group(1)) if m else None


def find_libllvm(use_ldconfig: bool = True) -> list[tuple[int, str]]:
    """All libLLVM files found, as (major version, path), newest first; unknown versions left out."""
    found: dict[str, int] = {}

    def add(path: str) -> None:
        real = os.path.realpath(path)
        if not os.path.isfile(real):
            return
        v = llvm_version(path)
        if v is not None and found.get(real, -1) < v:
            found[real] = v

    for d in LIB_DIRS:
        for path in glob.glob(os.path.join(d, "libLLVM*")):
            if re.search(r"\.(so(\.\d+)*|dylib)$", path):
                add(path)
    if use_ldconfig and not any(v >= LLVM_MIN for v in found.values()):
        try:
            out = subprocess.run(["ldconfig", "-p"], capture_output=True, text=True, timeout=10).stdout
            for line in out.splitlines():
                if "libLLVM" in line and "=>" in line:
                    add(line.split("=>")[-1].strip())
        except (OSError, subprocess.SubprocessError):
            pass
    return sorted(((v, p) for p, v in found.items()), key=lambda vp: (-vp[0], vp[1]))


def loaded_libllvm() -> str | None:
    """The libLLVM this process has loaded already (Linux), if any."""
    try:
        with open("/proc/self/maps") as f:
            for line in f:
                if "libLLVM" in line:
                    return line.split()[-1]
    except OSError:
        pass
    return None


def prepare_environment() -> None:
    """Point ``DRJIT_LIBLLVM_PATH`` at a good libLLVM before anything imports Dr.Jit (cheap; no import)."""
    if "drjit" in sys.modules:
        return
    lib, _ = choose_libllvm()
    if lib is not None:
        os.environ["DRJIT_LIBLLVM_PATH"] = lib


def choose_libllvm() -> tuple[str | None, str]:
    """A libLLVM that Dr.Jit can use (or None) and a sentence about what was found."""
    env = os.environ.get("DRJIT_LIBLLVM_PATH")
    if env:
        v = llvm_version(env)
        if os.path.isfile(env) and v is not None and v >= LLVM_MIN:
            return env, f"DRJIT_LIBLLVM_PATH={env} (LLVM {v})"
    libs = find_libllvm()
    good = [(v, p) for v, p in libs if v >= LLVM_MIN]
    note = ""
    if env:
        note = f"DRJIT_LIBLLVM_PATH={env} is not a libLLVM >= {LLVM_MIN}; "
    if good:
        return good[0][1], note + f"libLLVM {good[0][0]} at {good[0][1]}"
    if libs:
        have = ", ".join(f"{p} (LLVM {v})" for v, p in libs)
        return None, note + f"only libLLVM < {LLVM_MIN} found ({have}); Dr.Jit aborts on those"
    return None, note + "no libLLVM found"


def cuda_driver_present() -> bool:
    """A CUDA driver library is installed (cheap check before starting Dr.Jit's CUDA backend)."""
    if sys.platform == "darwin":
        return False
    return bool(ctypes.util.find_library("cuda")) or any(
        os.path.exists(p) for p in ("/usr/lib/x86_64-linux-gnu/libcuda.so.1", "/usr/lib64/libcuda.so.1",
                                    "/usr/lib/wsl/lib/libcuda.so.1"))


def _import_mitsuba() -> Any:
    import mitsuba as mi

    return mi


def setup_variant(requested: str | None = None) -> VariantInfo:
    """Pick, check and set the Mitsuba variant; ``requested`` (``--variant``) overrides the choice.

    Raises :class:`CityGeoError` for a variant that cannot load. Safe to call again: the same request
    returns the variant already set.
    """
    global _ACTIVE
    if _ACTIVE is not None and requested in (None, _ACTIVE.requested, _ACTIVE.name):
        return _ACTIVE
    notes: list[str] = []
    if "drjit" in sys.modules:  # too late to choose: judge the library Dr.Jit has loaded
        loaded = loaded_libllvm()
        v = llvm_version(loaded) if loaded else None
        lib = loaded if v is not None and v >= LLVM_MIN else None
        lib_note = (f"Dr.Jit was imported before citygeo could choose a libLLVM and loaded "
                    f"{loaded or 'none'}" + ("" if lib else f" (not >= {LLVM_MIN})"))
    else:
        lib, lib_note = choose_libllvm()
        if lib is not None:
            os.environ["DRJIT_LIBLLVM_PATH"] = lib

    if requested is not None:
        name = requested
        if name.startswith("llvm") and lib is None:
            raise CityGeoError(f"variant {name} needs libLLVM >= {LLVM_MIN}: {lib_note}. Fix: {LLVM_FIX}")
        if name.startswith("cuda") and not cuda_driver_present():
            raise CityGeoError(f"variant {name} needs an NVIDIA GPU with its CUDA driver; none found "
                               "(use --variant llvm_ad_rgb on the CPU)")
        candidates = [name]
    else:
        candidates = []
        if cuda_driver_present():
            candidates.append("cuda_ad_rgb")
        if lib is not None:
            candidates.append("llvm_ad_rgb")
        else:
            notes.append(f"the LLVM (CPU) variant is unavailable: {lib_note}")
        candidates.append("scalar_rgb")

    try:
        mi = _import_mitsuba()
    except ImportError as exc:
        raise CityGeoError(f"Mitsuba 3 is not installed ({exc}); pip install mitsuba") from exc
    configure_threads()  # Dr.Jit's pool, sized once before its first kernel (render.threads)
    available = set(mi.variants())
    errors: list[str] = []
    for name in candidates:
        if name not in available:
            errors.append(f"{name}: not in this Mitsuba build (has {', '.join(sorted(available))})")
            continue
        err = _try_variant(mi, name)
        if err is None:
            if name.startswith("scalar") and requested is None:
                msg = ("rendering with Mitsuba's scalar variant, one view at a time and ~50x slower: "
                       + "; ".join(notes + errors) + f". Fix: {LLVM_FIX}")
                warnings.warn(msg, VariantWarning, stacklevel=2)
                notes.append(msg)
            notes.extend(errors)
            _ACTIVE = VariantInfo(name, requested, lib if name.startswith("llvm") else None, notes)
            return _ACTIVE
        errors.append(f"{name}: {err}")
    raise CityGeoError("no Mitsuba variant could be loaded: " + "; ".join(errors))


def _try_variant(mi: Any, name: str) -> str | None:
    """Set ``name``; None if it works, else why not (never triggers an LLVM launch with a bad libLLVM)."""
    try:
        mi.set_variant(name)
    except Exception as exc:  # noqa: BLE001 - Mitsuba raises plain exceptions for unknown/unbuilt variants
        return str(exc)
    if name.startswith(("cuda", "llvm")):
        import drjit as dr

        backend = dr.JitBackend.CUDA if name.startswith("cuda") else dr.JitBackend.LLVM
        if not dr.has_backend(backend):
            return f"Dr.Jit's {backend.name} backend did not start"
    return None


def active_variant() -> VariantInfo | None:
    return _ACTIVE
