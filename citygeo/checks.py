"""The one place numeric command-line and config values are checked.

Every number a user gives (a CLI flag, a study TOML value, a training setting) goes through these
functions: it must be a finite number, in its range, and non-zero where zero means nothing. A bad value is
one clear :class:`~citygeo.errors.CityGeoError` naming the setting, never a quiet default, a NaN written
into an output, or a traceback later on.

Two forms of each check:

* ``positive(value, what)`` (and ``finite``, ``non_negative``, ``in_range``, ``integer``): return the value
  as ``float`` / ``int`` or raise :class:`CityGeoError` ``"{what}: must be ..., got {value}"``; config loaders
  and library functions call these;
* ``arg_positive`` (and ``arg_finite``, ``arg_non_negative``, ``arg_int(min_value)``, ``arg_range(lo, hi)``):
  argparse ``type=`` callables that raise :class:`argparse.ArgumentTypeError` with the same text (argparse
  prefixes the option name).

Compound values: :func:`check_pair` (a centre), :func:`check_size` (an AOI size in metres),
:func:`check_pixels` (an image size), :func:`check_pitch` (pitch angles), :func:`check_fields` (a table of
rules over a settings object, e.g. ``learn.settings.TRAIN_RULES``), :func:`check_name` (a name that becomes a folder),
:func:`check_memory` (refuse a job whose buffers cannot fit in memory).
"""

from __future__ import annotations

import argparse
import math
import re
import warnings
from collections.abc import Callable, Iterable
from typing import Any

from citygeo.errors import CityGeoError

MAX_PITCH_DEG = 90.0
"""Pitch values must lie strictly between -90 and 90 degrees (straight up or down has no yaw)."""
MAX_PIXELS_SIDE = 1 << 16
"""Largest image side in pixels."""


def _number(value: Any, what: str) -> float:
    if isinstance(value, bool):
        raise CityGeoError(f"{what}: not a number, got {value!r}")
    try:
        v = float(value)
    except (TypeError, ValueError, OverflowError):
        raise CityGeoError(f"{what}: not a number, got {value!r}") from None
    if not math.isfinite(v):
        raise CityGeoError(f"{what}: must be a finite number, got {value}")
    return v


def finite(value: Any, what: str = "value") -> float:
    """``value`` as a finite float."""
    return _number(value, what)


def positive(value: Any, what: str = "value") -> float:
    """A finite number > 0."""
    v = _number(value, what)
    if not v > 0:
        raise CityGeoError(f"{what}: must be positive, got {value}")
    return v


def non_negative(value: Any, what: str = "value") -> float:
    """A finite number >= 0."""
    v = _number(value, what)
    if v < 0:
        raise CityGeoError(f"{what}: must not be negative, got {value}")
    return v


def in_range(value: Any, lo: float, hi: float, what: str = "value", *, lo_open: bool = False,
             hi_open: bool = False) -> float:
    """A finite number in [lo, hi] (``lo_open`` / ``hi_open``: the end itself excluded)."""
    v = _number(value, what)
    if v < lo or v > hi or (lo_open and v == lo) or (hi_open and v == hi):
        left, right = "(" if lo_open else "[", ")" if hi_open else "]"
        raise CityGeoError(f"{what}: must be in {left}{lo:g}, {hi:g}{right}, got {value}")
    return v


def integer(value: Any, what: str = "value", min_value: int | None = None, max_value: int | None = None) -> int:
    """A whole number (``3`` or ``3.0``, not ``3.5``), at least ``min_value`` and at most ``max_value``."""
    if isinstance(value, bool):
        raise CityGeoError(f"{what}: not a whole number, got {value!r}")
    if isinstance(value, int):
        v = value
    else:
        f = _number(value, what)
        if f != int(f):
            raise CityGeoError(f"{what}: must be a whole number, got {value}")
        v = int(f)
    if min_value is not None and v < min_value:
        raise CityGeoError(f"{what}: must be at least {min_value}, got {value}")
    if max_value is not None and v > max_value:
        raise CityGeoError(f"{what}: must be at most {max_value}, got {value}")
    return v


# -- argparse type= callables ------------------------------------------------------------------------------

def _arg(check: Callable[..., Any], *args: Any, **kw: Any) -> Callable[[str], Any]:
    def parse(text: str) -> Any:
        try:
            return check(text, *args, what="", **kw)
        except CityGeoError as exc:
            raise argparse.ArgumentTypeError(str(exc).removeprefix(": ")) from None

    parse.__name__ = check.__name__  # argparse names the type in some messages
    return parse


arg_finite = _arg(finite)
arg_positive = _arg(positive)
arg_non_negative = _arg(non_negative)


def arg_int(min_value: int | None = None, max_value: int | None = None) -> Callable[[str], int]:
    """An argparse type: a whole number in [min_value, max_value]."""
    return _arg(integer, min_value=min_value, max_value=max_value)


def arg_range(lo: float, hi: float, *, lo_open: bool = False, hi_open: bool = False) -> Callable[[str], float]:
    """An argparse type: a finite number in [lo, hi] (ends excluded where asked)."""
    return _arg(in_range, lo, hi, lo_open=lo_open, hi_open=hi_open)


# -- compound values ---------------------------------------------------------------------------------------

def check_pair(values: Iterable[Any], what: str) -> tuple[float, float]:
    """Two finite numbers (a centre ``x, y`` or ``lat, lon``)."""
    vals = list(values)
    if len(vals) != 2:
        raise CityGeoError(f"{what}: give two numbers, got {len(vals)}")
    return finite(vals[0], what), finite(vals[1], what)


def renamed_argument(new_value: Any, old_value: Any, new: str, old: str, func: str) -> Any:
    """The value of an argument renamed from ``old`` to ``new`` in ``func``: the old keyword still works, with a
    :class:`DeprecationWarning` (both given: a :class:`TypeError`, as Python's own for a repeated argument)."""
    if old_value is None:
        return new_value
    if new_value is not None:
        raise TypeError(f"{func}() got {new}= and its older name {old}=; give {new}= only")
    warnings.warn(f"{func}({old}=...) is deprecated; use {new}= (the same value)", DeprecationWarning, stacklevel=3)
    return old_value


def check_size(values: Iterable[Any], what: str = "size", max_m: float = 1e6) -> tuple[float, float]:
    """An AOI size ``(W, H)`` in metres: finite, positive, at most ``max_m`` (1000 km)."""
    vals = list(values)
    if len(vals) != 2:
        raise CityGeoError(f"{what}: give W or W x H in metres")
    out = tuple(in_range(v, 0, max_m, what, lo_open=True) for v in vals)
    return out  # type: ignore[return-value]


def check_pixels(width: Any, height: Any, what: str = "image size") -> tuple[int, int]:
    """An image size in pixels: whole numbers from 2 to :data:`MAX_PIXELS_SIDE`."""
    w = integer(width, f"{what} width", 2, MAX_PIXELS_SIDE)
    h = integer(height, f"{what} height", 2, MAX_PIXELS_SIDE)
    return w, h


def check_pitch(values: Iterable[Any], what: str = "pitch") -> tuple[float, ...]:
    """Pitch angles in degrees: at least one, each finite and strictly between -90 and 90."""
    vals = tuple(in_range(v, -MAX_PITCH_DEG, MAX_PITCH_DEG, what, lo_open=True, hi_open=True) for v in values)
    if not vals:
        raise CityGeoError(f"{what}: at least one pitch value is needed")
    return vals


Rule = Callable[[Any, str], Any]
"""A check of one setting: ``rule(value, what)`` returns the value normalized or raises :class:`CityGeoError`."""


def check_fields(obj: Any, rules: dict[str, Rule], where: str = "") -> None:
    """Check the numeric attributes (or keys) of ``obj`` named in ``rules``; ``None`` values are skipped.

    Checked values are written back normalized (``int`` for whole-number rules).
    """
    pre = f"{where} " if where else ""
    for name, rule in rules.items():
        is_map = isinstance(obj, dict)
        value = obj.get(name) if is_map else getattr(obj, name, None)
        if value is None:
            continue
        checked = rule(value, f"{pre}{name}")
        if is_map:
            obj[name] = checked
        else:
            setattr(obj, name, checked)


_SAFE_NAME = re.compile(r"^[A-Za-z0-9_][A-Za-z0-9_.+=-]{0,99}$")


def check_name(name: Any, what: str = "name") -> str:
    """A name that becomes part of a folder name: letters, digits and ``_ . + = -``, not starting with a
    dot, no ``..``, at most 100 characters. ``../../x`` or ``a/b`` are refused (they would write outside
    the output folder)."""
    text = str(name)
    if not _SAFE_NAME.match(text) or ".." in text:
        raise CityGeoError(f"{what} {text!r}: use letters, digits and _ . + = - only (it names a folder; no "
                           "'/', '..' or leading '.')")
    return text


def available_memory() -> int | None:
    """Bytes of memory available to new allocations (``MemAvailable``), or None where unknown."""
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        return None
    return None


def check_memory(need_bytes: float, what: str) -> None:
    """Refuse (clear error) a job whose buffers need more than the available memory."""
    have = available_memory()
    if have is not None and need_bytes > have:
        raise CityGeoError(f"{what}: needs about {_gib(need_bytes)} of memory, {_gib(have)} is available; "
                           "use a smaller size")


def _gib(n: float) -> str:
    return f"{n / 2**30:.1f} GiB" if n < 2**50 else f"{n / 2**40:.3g} TiB"
