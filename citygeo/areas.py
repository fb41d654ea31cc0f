"""An area checked before any work: WGS84 bounds, its size against ``--max-area``, and whether it holds a building.

* :func:`check_degrees_bbox`: ``W,S,E,N`` degrees, latitude in ±90, longitude in ±180, west below east and south
  below north; where the numbers read latitude first would make a box, the error says so;
* :func:`check_area`: an area larger than ``--max-area`` km² (default :data:`DEFAULT_MAX_AREA_KM2`) is refused
  (an index of a country would run for days before it failed for want of disk);
* :func:`holds_building`: streams the sources until one building reaches the box (stops at the first), so an
  area with no building is refused before anything is built.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

from citygeo.errors import CityGeoError

DEFAULT_MAX_AREA_KM2 = 25.0
"""The largest area ``citygeo index`` and ``citygeo tiles`` take unless ``--max-area`` raises it (km²)."""
EARTH_RADIUS_KM = 6371.0088


def check_degrees_bbox(box: tuple[float, float, float, float], flag: str = "--bbox-wgs84") -> None:
    """Refuse a ``W,S,E,N`` box that is not one (one line naming every rule it breaks)."""
    w, s, e, n = box
    shown = ",".join(f"{v:g}" for v in box)
    problems = []
    for name, v in (("south", s), ("north", n)):
        if not -90 <= v <= 90:
            problems.append(f"latitude {v:g} ({name}) is beyond ±90")
    for name, v in (("west", w), ("east", e)):
        if not -180 <= v <= 180:
            problems.append(f"longitude {v:g} ({name}) is beyond ±180")
    if w >= e:
        problems.append(f"west {w:g} is not below east {e:g}")
    if s >= n:
        problems.append(f"south {s:g} is not below north {n:g}")
    if not problems:
        return
    hint = ""
    if abs(s) > 90 and abs(n) > 90 and -180 <= s < n <= 180 and -90 <= w < e <= 90:  # both "latitudes" are longitudes
        hint = f"; it looks like latitude first: give {s:g},{w:g},{n:g},{e:g} (lon,lat,lon,lat)"
    raise CityGeoError(f"{flag} {shown}: not W,S,E,N in degrees (lon,lat,lon,lat): {'; '.join(problems)}{hint}")


def wgs84_area_km2(box: tuple[float, float, float, float]) -> float:
    """The area of a ``W,S,E,N`` box on the sphere, in km²."""
    w, s, e, n = box
    return EARTH_RADIUS_KM ** 2 * math.radians(e - w) * abs(math.sin(math.radians(n)) - math.sin(math.radians(s)))


def check_area(km2: float, max_km2: float | None, what: str) -> None:
    """Refuse an area larger than ``max_km2`` (None: :data:`DEFAULT_MAX_AREA_KM2`)."""
    limit = DEFAULT_MAX_AREA_KM2 if max_km2 is None else float(max_km2)
    if not math.isfinite(km2) or km2 > limit:
        raise CityGeoError(f"{what}: {km2:,.2f} km², larger than the {limit:g} km² limit; give a smaller area, "
                           f"or raise the limit with --max-area KM2")


class _Found(BaseException):
    """A building reaches the box: stop streaming (a BaseException, so no reader's ``except Exception`` hides it)."""


class _BoxSink:
    """A :class:`citygeo.sources.stream.PolygonSink` that stops at the first polygon reaching the box."""

    def __init__(self, box: tuple[float, ...] | None, box_wgs84: tuple[float, ...] | None, crs: Any) -> None:
        from collections import Counter

        self.version: str | None = None
        self.crs: Any = None
        self.crs_name: str | None = None
        self.counts: Counter[str] = Counter()
        self.skipped: Counter[str] = Counter()
        self.repaired: Counter[str] = Counter()
        self.buildings = 0
        self.box, self.box_wgs84, self.user_crs = box, box_wgs84, crs

    def add_building(self, source_id: str, *, measured_height: float | None = None,
                     attributes: dict[str, Any] | None = None) -> int:
        self.buildings += 1
        return self.buildings - 1

    def add_part(self, building: int) -> None:
        pass

    def skip(self, reason: str, n: int = 1) -> None:
        self.skipped[reason] += n

    def end_buildings(self) -> None:
        pass

    def target(self) -> tuple[float, ...] | None:
        if self.box is None and self.box_wgs84 is not None:
            from citygeo.crs import wgs84_box_in

            crs = self.user_crs or self.crs
            if crs is None:
                return None
            self.box = wgs84_box_in(crs, *self.box_wgs84) or (math.nan,) * 4
        return self.box

    def add_polygon(self, building: int, exterior: Any, interiors: Any = (), surface: Any = None,
                    key: str | None = None) -> bool:
        import numpy as np

        box = self.target()
        ring = np.asarray(exterior, np.float64)
        if box is None or ring.ndim != 2 or ring.shape[1] < 2 or not len(ring):
            return True
        xy = ring[:, :2][np.isfinite(ring[:, :2]).all(axis=1)]
        if len(xy) and xy[:, 0].min() <= box[2] and xy[:, 0].max() >= box[0] and xy[:, 1].min() <= box[3] \
                and xy[:, 1].max() >= box[1]:
            raise _Found
        return True


def holds_building(paths: list[Path], bbox: tuple[float, ...] | None = None,
                   bbox_wgs84: tuple[float, ...] | None = None, crs: Any = None) -> bool:
    """Whether a building of ``paths`` reaches the box (model CRS ``bbox``, or ``bbox_wgs84`` degrees); CityGML
    and CityJSON are streamed up to the first one, other formats read whole."""
    from citygeo.crs import wgs84_box_in
    from citygeo.extent import sources_extent
    from citygeo.sources import detect_format
    from citygeo.sources.stream import stream_buildings

    for path in paths:
        if detect_format(path) in ("citygml", "cityjson"):
            try:
                stream_buildings(path, _BoxSink(bbox, bbox_wgs84, crs), crs)  # type: ignore[arg-type]
            except _Found:
                return True
            continue
        ext, src_crs = sources_extent([path], crs)
        box = bbox if bbox is not None else wgs84_box_in(src_crs, *bbox_wgs84)  # type: ignore[misc]
        if box is not None and ext[0] <= box[2] and ext[2] >= box[0] and ext[1] <= box[3] and ext[3] >= box[1]:
            return True
    return False


__all__ = ["DEFAULT_MAX_AREA_KM2", "check_area", "check_degrees_bbox", "holds_building", "wgs84_area_km2"]
