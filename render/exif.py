"""A photo's horizontal field of view from its EXIF tags (``citygeo locate ... --photo IMG.jpg``).

Read with Pillow, from the file's header only (the pixels are not decoded; the size limit of
:func:`render.query_images.image_size` applies). In order:

1. **FocalLengthIn35mmFilm** (tag 0xA405): the focal length a full-frame camera (36 x 24 mm, diagonal
   43.27 mm) would need for the same view, the crop-factor convention being the diagonal: the photo's
   half-diagonal subtends ``atan(21.63 / f35)``, and its horizontal half-angle follows from its aspect:
   ``tan(hfov / 2) = 21.63 * W / sqrt(W^2 + H^2) / f35``.
2. **FocalLength** (0x920A, mm) with **FocalPlaneXResolution** (0xA20E, pixels per unit) and
   **FocalPlaneResolutionUnit** (0xA210: 2 inch, 3 cm, 4 mm, 5 um; default inch): the focal length in
   pixels ``f = FocalLength * resolution / unit_mm`` of an image of **PixelXDimension** (0xA002) columns
   (the file's own width where absent), so ``hfov = 2 atan(W / (2 f))``, scaled to the file's width.

**Orientation** (0x0112) 5-8 means the picture is shown turned by 90 degrees: the displayed width is the
stored height, and the field of view is given for the displayed picture (the one a segmenter sees when it
honours the tag; a label map is expected in that orientation). A photo with neither focal length is an
error that says so.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from citygeo.errors import CityGeoError
from render.query_images import image_size

EXIF_IFD = 0x8769
ORIENTATION = 0x0112
FOCAL_LENGTH = 0x920A
FOCAL_35MM = 0xA405
FOCAL_PLANE_X_RES = 0xA20E
FOCAL_PLANE_UNIT = 0xA210
PIXEL_X = 0xA002
PIXEL_Y = 0xA003
UNIT_MM = {1: 25.4, 2: 25.4, 3: 10.0, 4: 1.0, 5: 0.001}
"""FocalPlaneResolutionUnit to millimetres (1, 'no unit', is read as inches, as EXIF's default)."""
FULL_FRAME_HALF_DIAGONAL_MM = math.hypot(36.0, 24.0) / 2


@dataclass(frozen=True)
class PhotoCamera:
    """What a photo's EXIF says about its camera: the displayed ``size`` (width, height), the horizontal
    ``fov_deg`` and how it was found (``source``, ``tags``)."""

    size: tuple[int, int]
    fov_deg: float
    source: str
    tags: dict[str, Any]

    def as_dict(self) -> dict[str, Any]:
        return {"size": list(self.size), "fov_deg": self.fov_deg, "source": self.source, "tags": self.tags}


def _number(v: Any) -> float | None:
    """An EXIF rational or number as a float (None where missing, zero or not a number)."""
    if v is None:
        return None
    if isinstance(v, tuple) and len(v) == 2:
        v = v[0] / v[1] if v[1] else 0
    try:
        f = float(v)
    except (TypeError, ValueError, ZeroDivisionError):
        return None
    return f if math.isfinite(f) and f > 0 else None


def read_exif(path: str | Path) -> tuple[tuple[int, int], dict[int, Any]]:
    """The stored (width, height) and the EXIF tags (IFD0 and the Exif IFD, by tag number) of a photo."""
    from PIL import Image, UnidentifiedImageError

    what = f"--photo {path}"
    w, h, fmt = image_size(path, what)
    try:
        with Image.open(path, formats=[fmt.upper()]) as im:
            exif = im.getexif()
            tags = dict(exif)
            tags.update(exif.get_ifd(EXIF_IFD))
    except (UnidentifiedImageError, OSError, SyntaxError, ValueError) as exc:
        raise CityGeoError(f"{what}: unreadable EXIF ({str(exc)[:120]})") from None
    return (w, h), tags


def photo_camera(path: str | Path) -> PhotoCamera:
    """The field of view of a photo from its EXIF (see the module doc)."""
    (w, h), tags = read_exif(path)
    orient = int(tags.get(ORIENTATION, 1) or 1)
    turned = orient in (5, 6, 7, 8)
    dw, dh = (h, w) if turned else (w, h)
    seen = {"Orientation": orient}
    f35 = _number(tags.get(FOCAL_35MM))
    if f35 is not None:
        seen["FocalLengthIn35mmFilm"] = f35
        half = FULL_FRAME_HALF_DIAGONAL_MM * dw / math.hypot(dw, dh)
        return PhotoCamera((dw, dh), math.degrees(2 * math.atan(half / f35)), "FocalLengthIn35mmFilm", seen)
    focal = _number(tags.get(FOCAL_LENGTH))
    res = _number(tags.get(FOCAL_PLANE_X_RES))
    if focal is not None and res is not None:
        unit = int(tags.get(FOCAL_PLANE_UNIT, 2) or 2)
        if unit not in UNIT_MM:
            raise CityGeoError(f"--photo {path}: FocalPlaneResolutionUnit {unit} is not an EXIF unit (2 inch, 3 cm, "
                               "4 mm, 5 um)")
        f_px = focal * res / UNIT_MM[unit]  # pixels of an image PixelXDimension wide
        ref_w = _number(tags.get(PIXEL_X)) or float(w)
        f_px *= w / ref_w  # in this file's pixels
        seen.update({"FocalLength": focal, "FocalPlaneXResolution": res, "FocalPlaneResolutionUnit": unit,
                     "PixelXDimension": ref_w})
        return PhotoCamera((dw, dh), math.degrees(2 * math.atan(dw / (2 * f_px))),
                           "FocalLength+FocalPlaneXResolution", seen)
    have = "a FocalLength but no FocalPlaneXResolution" if focal is not None else "no focal length"
    raise CityGeoError(f"--photo {path}: EXIF has {have} (FocalLengthIn35mmFilm, or FocalLength with "
                       "FocalPlaneXResolution); give the field of view with --fov DEG or search it with "
                       "--fov-range A:B")
