"""Priors of a query over an index: a GPS disc (and optionally a compass heading), from flags or columns.

A :class:`Prior` is a disc (centre ``x, y`` in the index's CRS, ``radius_m``) and, optionally, a heading
(``heading_deg`` clockwise from north, ``heading_tol_deg`` either side). The search over the index takes its
seeds from the index views inside the disc (within half a grid diagonal of it, so a true position near the
rim still has its nearest views) and, with a heading, within the tolerance of it (plus half a yaw step).

Sources, in this order:

* flags for every query: ``--prior-xy X,Y`` (the index's CRS) or ``--prior LAT,LON`` (WGS84), ``--radius M``
  (default :data:`DEFAULT_RADIUS_M`), ``--prior-heading DEG --heading-tol DEG`` (default tolerance
  :data:`DEFAULT_HEADING_TOL_DEG`);
* else a query table's columns, per query: ``gps_x, gps_y`` (the index's CRS) or ``gps_lat, gps_lon``
  (WGS84), ``gps_radius_m`` (else ``--radius`` or the default); a row with a missing fix has no prior;
* ``--no-prior`` ignores the columns (one query set located both ways).

Mistakes are one clear error each: a radius of 0 m or less, a disc that misses the index's area, a
heading tolerance without a heading, a prior flag together with ``--no-prior``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from citygeo.angles import angle_diff_deg, yaw_from_heading
from citygeo.errors import CityGeoError

DEFAULT_RADIUS_M = 30.0
DEFAULT_HEADING_TOL_DEG = 30.0
GPS_XY = ("gps_x", "gps_y")
GPS_LATLON = ("gps_lat", "gps_lon")
GPS_RADIUS = "gps_radius_m"
GPS_COLUMNS = (*GPS_XY, *GPS_LATLON, GPS_RADIUS)
"""The query-table columns of a per-query prior; carried through ``render --poses`` into predictions."""


@dataclass(frozen=True)
class Prior:
    """A GPS disc in the index's CRS and an optional heading (see the module doc)."""

    x: float
    y: float
    radius_m: float
    heading_deg: float | None = None
    heading_tol_deg: float = DEFAULT_HEADING_TOL_DEG

    @property
    def yaw_deg(self) -> float | None:
        """The heading as a yaw (counter-clockwise from east, citygeo's convention)."""
        return None if self.heading_deg is None else float(yaw_from_heading(self.heading_deg))

    @staticmethod
    def from_xy(x: float, y: float, radius_m: float = DEFAULT_RADIUS_M, heading_deg: float | None = None,
                heading_tol_deg: float | None = None) -> Prior:
        """A prior in the map's CRS (radius checked; heading clockwise from north)."""
        if not (math.isfinite(float(x)) and math.isfinite(float(y))):
            raise CityGeoError(f"the prior ({x}, {y}): not a position")
        if heading_deg is not None and not math.isfinite(float(heading_deg)):
            raise CityGeoError(f"the prior's heading {heading_deg}: not a number of degrees")
        tol = DEFAULT_HEADING_TOL_DEG if heading_tol_deg is None else float(heading_tol_deg)
        if not (0 < tol <= 180):
            raise CityGeoError(f"the prior's heading tolerance {tol:g}: must be more than 0 and at most 180 degrees")
        return Prior(float(x), float(y), check_radius(radius_m), None if heading_deg is None else
                     float(heading_deg) % 360.0, tol)

    @staticmethod
    def from_latlon(meta: dict[str, Any], lat: float, lon: float, radius_m: float = DEFAULT_RADIUS_M,
                    heading_deg: float | None = None, heading_tol_deg: float | None = None) -> Prior:
        """A prior in WGS84 degrees, in the CRS of the map whose metadata is ``meta``."""
        if not (-90 <= float(lat) <= 90 and -180 <= float(lon) <= 180):
            raise CityGeoError(f"the prior {lat},{lon}: not LAT,LON in degrees")
        xs, ys = to_index_xy(meta, np.array([lat]), np.array([lon]))
        return Prior.from_xy(float(xs[0]), float(ys[0]), radius_m, heading_deg, heading_tol_deg)

    def as_dict(self) -> dict[str, Any]:
        return {"x": self.x, "y": self.y, "radius_m": self.radius_m, "heading_deg": self.heading_deg,
                "heading_tol_deg": self.heading_tol_deg if self.heading_deg is not None else None}


def check_radius(radius: float, what: str = "--radius") -> float:
    """A positive, finite radius in metres."""
    r = float(radius)
    if not (math.isfinite(r) and r > 0):
        raise CityGeoError(f"{what} {radius:g}: the prior's radius must be more than 0 m")
    return r


def parse_pair(text: str, what: str) -> tuple[float, float]:
    try:
        a, b = (float(v) for v in str(text).split(","))
        if not (math.isfinite(a) and math.isfinite(b)):
            raise ValueError
    except ValueError:
        raise CityGeoError(f"{what} {text!r}: give two numbers separated by a comma") from None
    return a, b


def to_index_xy(meta: dict[str, Any], lat: np.ndarray, lon: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """WGS84 latitudes and longitudes to the index's CRS."""
    from citygeo.crs import from_wgs84, parse_crs

    crs = parse_crs(meta.get("crs_wkt") or meta.get("crs"))
    if crs is None:
        raise CityGeoError("a prior in WGS84 needs a map with a CRS; give it in the map's coordinates (--prior-xy)")
    x, y = from_wgs84(crs).transform(np.asarray(lon, float), np.asarray(lat, float))
    return np.asarray(x, float), np.asarray(y, float)


def check_inside(meta: dict[str, Any], prior: Prior, what: str) -> None:
    """The disc must reach the index's area (``extent.bbox``)."""
    x0, y0, x1, y1 = (float(v) for v in meta["extent"]["bbox"])
    dx = max(x0 - prior.x, 0.0, prior.x - x1)
    dy = max(y0 - prior.y, 0.0, prior.y - y1)
    if math.hypot(dx, dy) > prior.radius_m:
        raise CityGeoError(f"{what} ({prior.x:.1f}, {prior.y:.1f}, radius {prior.radius_m:g} m) lies outside the "
                           f"index's area [{x0:.0f}, {y0:.0f}, {x1:.0f}, {y1:.0f}] ({meta['crs']})")


def flag_prior(meta: dict[str, Any], *, prior_xy: str | None = None, prior_latlon: str | None = None,
               radius: float | None = None, heading: float | None = None, heading_tol: float | None = None,
               no_prior: bool = False) -> Prior | None:
    """The prior the flags give for every query (None when they give none); see the module doc."""
    if radius is not None:
        check_radius(radius)
    if heading_tol is not None:
        if heading is None:
            raise CityGeoError("--heading-tol needs --prior-heading DEG")
        if not (math.isfinite(heading_tol) and 0 < heading_tol <= 180):
            raise CityGeoError(f"--heading-tol {heading_tol:g}: must be more than 0 and at most 180 degrees")
    if heading is not None and not math.isfinite(heading):
        raise CityGeoError(f"--prior-heading {heading}: not a number of degrees")
    given = prior_xy is not None or prior_latlon is not None
    if no_prior and (given or heading is not None):
        raise CityGeoError("--no-prior ignores every prior: drop --prior-xy / --prior / --prior-heading, or it")
    if prior_xy is not None and prior_latlon is not None:
        raise CityGeoError("give the prior either as --prior-xy X,Y or as --prior LAT,LON, not both")
    if not given:
        if heading is not None:
            raise CityGeoError("--prior-heading needs a position prior too (--prior-xy X,Y or --prior LAT,LON)")
        return None
    if prior_xy is not None:
        x, y = parse_pair(prior_xy, "--prior-xy")
        what = f"--prior-xy {prior_xy}"
    else:
        lat, lon = parse_pair(prior_latlon, "--prior")  # type: ignore[arg-type]
        if not (-90 <= lat <= 90 and -180 <= lon <= 180):
            raise CityGeoError(f"--prior {prior_latlon}: not LAT,LON in degrees")
        xs, ys = to_index_xy(meta, np.array([lat]), np.array([lon]))
        x, y = float(xs[0]), float(ys[0])
        what = f"--prior {prior_latlon}"
    prior = Prior(x, y, radius if radius is not None else DEFAULT_RADIUS_M,
                  None if heading is None else float(heading) % 360.0,
                  heading_tol if heading_tol is not None else DEFAULT_HEADING_TOL_DEG)
    check_inside(meta, prior, what)
    return prior


def column_priors(meta: dict[str, Any], table: Any, radius: float | None = None) -> list[Prior | None]:
    """Per-query priors from a query table's ``gps_*`` columns (None for rows without a fix)."""
    cols = set(table.columns)
    n = len(table)
    if set(GPS_XY) <= cols:
        x, y = (table[c].to_numpy(np.float64) for c in GPS_XY)
    elif set(GPS_LATLON) <= cols:
        lat, lon = (table[c].to_numpy(np.float64) for c in GPS_LATLON)
        ok = np.isfinite(lat) & np.isfinite(lon)
        x, y = np.full(n, np.nan), np.full(n, np.nan)
        if ok.any():
            x[ok], y[ok] = to_index_xy(meta, lat[ok], lon[ok])
    else:
        return [None] * n
    if radius is not None:
        r = np.full(n, check_radius(radius))
    elif GPS_RADIUS in cols:
        r = table[GPS_RADIUS].to_numpy(np.float64)
    else:
        r = np.full(n, DEFAULT_RADIUS_M)
    out: list[Prior | None] = []
    for i in range(n):
        if not (np.isfinite(x[i]) and np.isfinite(y[i])):
            out.append(None)
            continue
        p = Prior(float(x[i]), float(y[i]), check_radius(r[i], f"query {i}: {GPS_RADIUS}"))
        check_inside(meta, p, f"query {i}'s prior")
        out.append(p)
    return out


def yaw_gap(a: np.ndarray, b: float) -> np.ndarray:
    """Angles between yaws ``a`` and ``b`` in degrees (0-180)."""
    return angle_diff_deg(a, b)


def in_prior(prior: Prior, x: np.ndarray, y: np.ndarray, yaw: np.ndarray, slack_m: float, slack_deg: float
             ) -> np.ndarray:
    """Which views (positions, yaws) may seed a search under ``prior`` (see the module doc)."""
    ok = np.hypot(np.asarray(x) - prior.x, np.asarray(y) - prior.y) <= prior.radius_m + slack_m
    if prior.yaw_deg is not None:
        ok &= yaw_gap(yaw, prior.yaw_deg) <= prior.heading_tol_deg + slack_deg
    return ok


GRAZE_SHARE = 0.1
"""A prior's disc with less of its area inside the map's than this only grazes it: no answer is ``localized``."""


def disc_share_inside(prior: Prior, bbox: tuple[float, float, float, float] | list[float], n: int = 41) -> float:
    """The share of the prior's disc inside ``bbox`` (x0, y0, x1, y1), on an ``n`` x ``n`` grid of the disc."""
    x0, y0, x1, y1 = (float(v) for v in bbox)
    t = np.linspace(-1.0, 1.0, n)
    gx, gy = np.meshgrid(t, t)
    disc = gx ** 2 + gy ** 2 <= 1.0
    px, py = prior.x + prior.radius_m * gx[disc], prior.y + prior.radius_m * gy[disc]
    return float(np.mean((px >= x0) & (px <= x1) & (py >= y0) & (py <= y1)))
