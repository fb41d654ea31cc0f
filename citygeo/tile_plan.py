"""The tiling plan of ``citygeo tiles``: the tile grid laid over an area, and the area given as a box in the
model CRS or in WGS84 degrees (:mod:`citygeo.tiles` has the whole story)."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import shapely
from pyproj import CRS

from citygeo.crs import from_wgs84, swapped_note, wgs84_box_in
from citygeo.errors import CityGeoError


@dataclass(frozen=True)
class TileGrid:
    """``nx`` x ``ny`` square tiles of ``tile`` metres from ``(x0, y0)`` in the model CRS."""

    x0: float
    y0: float
    tile: float
    nx: int
    ny: int

    @staticmethod
    def cover(bbox: tuple[float, float, float, float], tile: float) -> TileGrid:
        minx, miny, maxx, maxy = bbox
        nx = max(1, math.ceil((maxx - minx) / tile - 1e-9))
        ny = max(1, math.ceil((maxy - miny) / tile - 1e-9))
        return TileGrid(float(minx), float(miny), float(tile), nx, ny)

    @staticmethod
    def name(ix: int, iy: int) -> str:
        return f"tile_{ix}_{iy}"

    def origin(self, ix: int, iy: int) -> tuple[float, float]:
        return (self.x0 + ix * self.tile, self.y0 + iy * self.tile)

    def bounds(self, ix: int, iy: int) -> tuple[float, float, float, float]:
        x, y = self.origin(ix, iy)
        return (x, y, x + self.tile, y + self.tile)

    def touching(self, bounds: tuple[float, float, float, float], margin: float) -> list[tuple[int, int]]:
        """Tiles whose box grown by ``margin`` meets the rectangle ``bounds`` (edges included)."""
        minx, miny, maxx, maxy = bounds
        t = self.tile
        out = []
        for ix in range(max(0, math.floor((minx - margin - self.x0) / t) - 1),
                        min(self.nx, math.floor((maxx + margin - self.x0) / t) + 2)):
            bx0, _, bx1, _ = self.bounds(ix, 0)
            if minx > bx1 + margin or maxx < bx0 - margin:
                continue
            for iy in range(max(0, math.floor((miny - margin - self.y0) / t) - 1),
                            min(self.ny, math.floor((maxy + margin - self.y0) / t) + 2)):
                _, by0, _, by1 = self.bounds(0, iy)
                if miny <= by1 + margin and maxy >= by0 - margin:
                    out.append((ix, iy))
        return out

    def as_dict(self) -> dict[str, Any]:
        return {"origin": [self.x0, self.y0], "tile": self.tile, "nx": self.nx, "ny": self.ny,
                "bbox": [self.x0, self.y0, self.x0 + self.nx * self.tile, self.y0 + self.ny * self.tile]}


def parse_bbox(text: str, what: str = "--bbox") -> tuple[float, float, float, float]:
    """``MINX,MINY,MAXX,MAXY`` (four numbers, min below max)."""
    try:
        vals = tuple(float(v) for v in text.split(","))
        if len(vals) != 4 or not all(math.isfinite(v) for v in vals):
            raise ValueError
    except ValueError:
        raise CityGeoError(f"bad {what} {text!r}: use four numbers MINX,MINY,MAXX,MAXY separated by commas"
                           ) from None
    if "wgs84" in what:  # degrees: every rule named, a likely latitude-first order too
        from citygeo.areas import check_degrees_bbox

        check_degrees_bbox(vals, what)  # type: ignore[arg-type]
    if vals[0] >= vals[2] or vals[1] >= vals[3]:
        raise CityGeoError(f"bad {what} {text!r}: the minimum must be below the maximum in x and y")
    return vals  # type: ignore[return-value]


def bbox_from_degrees(bbox: tuple[float, float, float, float], crs: CRS) -> tuple[float, float, float, float]:
    w, s, e, n = bbox
    if not (-180 <= w < e <= 180 and -90 <= s < n <= 90):
        hint = ""
        if wgs84_box_in(crs, s, w, n, e) is not None:
            hint = f"; if you meant latitude first, give {s},{w},{n},{e}"
        raise CityGeoError(f"--bbox-wgs84 {w},{s},{e},{n} is not W,S,E,N in degrees (lon,lat,lon,lat){hint}")
    return tuple(float(v) for v in from_wgs84(crs).transform_bounds(w, s, e, n, densify_pts=21))  # type: ignore


def swapped_bbox_note(bbox_wgs84: tuple[float, ...] | None, crs: CRS, extent: list[float] | None) -> str:
    """:func:`citygeo.crs.swapped_note` where ``--bbox-wgs84`` read latitude first would cover the data."""
    if bbox_wgs84 is None or extent is None:
        return ""
    w, s, e, n = bbox_wgs84
    box = wgs84_box_in(crs, s, w, n, e)
    if box is None or not shapely.box(*box).intersects(shapely.box(*extent)):
        return ""
    return swapped_note("--bbox-wgs84", "W,S,E,N (longitude first)", f"{s},{w},{n},{e}")


__all__ = ["TileGrid", "parse_bbox", "swapped_bbox_note", "bbox_from_degrees"]
