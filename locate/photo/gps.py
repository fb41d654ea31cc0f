"""A photo's EXIF GPS fix: position, horizontal accuracy and compass direction (the prior of its query).

Read with Pillow from the GPS IFD (0x8825): **GPSLatitude** / **GPSLatitudeRef** and **GPSLongitude** /
**GPSLongitudeRef** (degrees, minutes, seconds as rationals; S and W negative), **GPSHPositioningError**
(metres, the radius of the prior; :data:`DEFAULT_ACCURACY_M` where absent) and **GPSImgDirection** (degrees
clockwise from north, true or magnetic alike: the heading prior, within :data:`HEADING_TOL_DEG`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

GPS_IFD = 0x8825
LAT_REF, LAT, LON_REF, LON = 1, 2, 3, 4
IMG_DIRECTION = 17
H_POSITIONING_ERROR = 31
DEFAULT_ACCURACY_M = 30.0
HEADING_TOL_DEG = 30.0


@dataclass(frozen=True)
class PhotoFix:
    """A photo's GPS fix (see the module doc)."""

    lat: float
    lon: float
    accuracy_m: float
    accuracy_given: bool
    heading_deg: float | None

    def as_dict(self) -> dict[str, Any]:
        return {"lat": self.lat, "lon": self.lon, "accuracy_m": self.accuracy_m,
                "accuracy_given": self.accuracy_given, "heading_deg": self.heading_deg}


def _num(v: Any) -> float | None:
    try:
        if isinstance(v, tuple) and len(v) == 2:
            return float(v[0]) / float(v[1]) if v[1] else None
        f = float(v)
        return f if math.isfinite(f) else None
    except (TypeError, ValueError, ZeroDivisionError):
        return None


def _dms(v: Any) -> float | None:
    if not isinstance(v, (tuple, list)) or len(v) != 3:
        return _num(v)
    parts = [_num(p) for p in v]
    if any(p is None for p in parts):
        return None
    d, m, s = parts  # type: ignore[misc]
    return d + m / 60.0 + s / 3600.0


def photo_fix(path: str | Path) -> PhotoFix | None:
    """The GPS fix in a photo's EXIF (None where it has none, or an unusable one)."""
    from PIL import Image, UnidentifiedImageError

    try:
        with Image.open(path) as im:
            gps = dict(im.getexif().get_ifd(GPS_IFD))
    except (UnidentifiedImageError, OSError, SyntaxError, ValueError):
        return None
    lat, lon = _dms(gps.get(LAT)), _dms(gps.get(LON))
    if lat is None or lon is None:
        return None
    if str(gps.get(LAT_REF, "N")).upper().startswith("S"):
        lat = -lat
    if str(gps.get(LON_REF, "E")).upper().startswith("W"):
        lon = -lon
    if not (-90 <= lat <= 90 and -180 <= lon <= 180) or (lat == 0 and lon == 0):
        return None
    acc = _num(gps.get(H_POSITIONING_ERROR))
    given = acc is not None and acc > 0
    head = _num(gps.get(IMG_DIRECTION))
    return PhotoFix(lat, lon, float(acc) if given else DEFAULT_ACCURACY_M, given,
                    None if head is None else float(head) % 360.0)
