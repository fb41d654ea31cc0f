"""Query images from PNG files (the single-query forms of ``citygeo locate``)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from citygeo.errors import CityGeoError
from citygeo.images import read_image


def read_png(path: str | Path, kind: str, size: tuple[int, int]) -> np.ndarray:
    """A query image as (h, w) numpy: edges/faces 0/1 uint8 from an 8-bit single-channel PNG, depth uint16
    (decoded bounded: :func:`citygeo.images.read_image`, a real PNG of the run's size)."""
    p = Path(path)
    pic = read_image(p, f"--{kind} {p}", formats=("png",), expect=tuple(size), expected_by="the run expects")
    mode, arr = pic.mode, pic.pixels
    if arr.ndim != 2:
        raise CityGeoError(f"--{kind} {p}: a {mode} image with {arr.shape[-1]} channels; expected a single-channel "
                           "(grayscale) PNG")
    w, h = size
    if arr.shape != (h, w):
        raise CityGeoError(f"--{kind} {p}: {arr.shape[1]}x{arr.shape[0]} pixels; the run expects {w}x{h}")
    if kind == "depth":
        if arr.dtype not in (np.uint16, np.int32) and mode not in ("I;16", "I"):
            raise CityGeoError(f"--depth {p}: a {mode} image; expected a 16-bit PNG (value / 65535 * depth_far)")
        return np.clip(arr, 0, 65535).astype(np.uint16)
    if arr.dtype != np.uint8 and mode not in ("1", "L", "P"):
        raise CityGeoError(f"--{kind} {p}: a {mode} image; expected an 8-bit single-channel PNG")
    return (arr > 0).astype(np.uint8)
