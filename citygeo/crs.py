"""Coordinate reference systems: parsing the ways city models name them, and local UTM zones."""

from __future__ import annotations

import math
import re

from pyproj import CRS, Transformer
from pyproj.exceptions import CRSError as _PyprojCRSError

from citygeo.angles import wrap_deg
from citygeo.errors import CRSError

_EPSG_CODE = re.compile(r"EPSG[:/]+(?:[0-9.]*[:/]+)?(\d{4,6})", re.IGNORECASE)

CRS_HINT = "pass the model's CRS with --crs (e.g. --crs EPSG:25833)"


def parse_crs(name: str | int | CRS | None) -> CRS | None:
    """Parse a CRS as written in CityGML ``srsName``, CityJSON ``referenceSystem`` or by a user.

    Handles plain ``EPSG:25833``, ``urn:ogc:def:crs:EPSG::25833``, the OGC http URIs and compound URNs
    such as ``urn:ogc:def:crs,crs:EPSG:6.12:25833,crs:EPSG:6.12:5783``. For compound systems only the
    horizontal part is kept: citygeo works in a metric plane and handles heights itself.
    Returns ``None`` for ``None`` or an empty string; raises :class:`CRSError` when unknown.
    """
    if name is None or name == "":
        return None
    if isinstance(name, CRS):
        return _horizontal(name)
    if isinstance(name, int):
        name = f"EPSG:{name}"
    text = str(name).strip()
    codes = _EPSG_CODE.findall(text)
    try:
        if codes:
            return _horizontal(CRS.from_epsg(int(codes[0])))
        return _horizontal(CRS.from_user_input(text))
    except _PyprojCRSError as exc:
        raise CRSError(f"unknown coordinate reference system {text!r}; {CRS_HINT}") from exc


def declared_crs(name: str | int | CRS | None) -> CRS | None:
    """The CRS as a file or a user names it, a compound one kept whole (``EPSG:7415``: RD New + NAP height;
    a compound URN of two codes as ``EPSG:25833+5783``); None where it cannot be parsed."""
    if name is None or name == "":
        return None
    if isinstance(name, CRS):
        return name
    text = f"EPSG:{name}" if isinstance(name, int) else str(name).strip()
    codes = _EPSG_CODE.findall(text)
    try:
        if len(codes) > 1:
            return CRS.from_user_input("EPSG:" + "+".join(codes[:2]))
        return CRS.from_epsg(int(codes[0])) if codes else CRS.from_user_input(text)
    except _PyprojCRSError:
        return None


def compound_label(name: str | int | CRS | None, horizontal: CRS | None) -> str | None:
    """The declared CRS's name where it is a compound one whose horizontal part is ``horizontal``, else None."""
    full = declared_crs(name)
    if full is None or horizontal is None or not full.is_compound or _horizontal(full) != horizontal:
        return None
    epsg = full.to_epsg()
    if epsg:
        return f"EPSG:{epsg}"
    codes = [sub.to_epsg() for sub in full.sub_crs_list]
    return "EPSG:" + "+".join(map(str, codes)) if all(codes) else full.name


def _horizontal(crs: CRS) -> CRS:
    if crs.is_compound:
        for sub in crs.sub_crs_list:
            if not sub.is_vertical:
                return sub
    return crs


def check_metric(crs: CRS | None, what: str = "") -> None:
    """Raise :class:`CRSError` unless ``crs`` is a projected CRS in metres (``what`` prefixes the message)."""
    pre = f"{what}: " if what else ""
    if crs is None:
        raise CRSError(f"{pre}no coordinate reference system; {CRS_HINT}")
    if crs.is_geographic or not crs.is_projected:
        raise CRSError(f"{pre}{crs_label(crs)} is a geographic CRS (degrees); citygeo needs a projected CRS in "
                       "metres: pass one with --crs (e.g. the local UTM zone, --crs EPSG:25833)")
    units = {a.unit_name for a in crs.axis_info[:2]}
    if not units <= {"metre", "meter", "m"}:
        raise CRSError(f"{pre}{crs_label(crs)} is not in metres ({', '.join(sorted(units))}); "
                       "pass a metric CRS with --crs")


def check_extent(crs: CRS | None, extent: tuple[float, ...] | list[float] | None, what: str = "") -> None:
    """Raise :class:`CRSError` when the coordinates cannot be in ``crs``: beyond +-180 / +-90 for degrees
    (metre coordinates declared as EPSG:4326), or, for a projected CRS, not mappable to longitudes and
    latitudes. ``extent`` is (minx, miny, maxx, maxy) in the file's coordinates."""
    if crs is None or extent is None or not all(math.isfinite(v) for v in extent):
        return
    pre = f"{what}: " if what else ""
    x0, y0, x1, y1 = extent
    if crs.is_geographic:
        ax, ay = max(abs(x0), abs(x1)), max(abs(y0), abs(y1))
        if max(ax, ay) > 180 or min(ax, ay) > 90:
            raise CRSError(f"{pre}declares {crs_label(crs)} (degrees), but its coordinates reach x {x1:.0f}, y "
                           f"{y1:.0f}: they are not longitudes and latitudes; {CRS_HINT}")
        return
    lons, lats = to_wgs84(crs).transform([x0, x1, x0, x1], [y0, y0, y1, y1], errcheck=False)
    if not all(math.isfinite(v) for v in (*lons, *lats)) or max(abs(v) for v in lats) > 90:
        raise CRSError(f"{pre}its coordinates (x {x0:.0f} .. {x1:.0f}, y {y0:.0f} .. {y1:.0f}) lie outside "
                       f"the range of {crs_label(crs)}; {CRS_HINT}")


def crs_label(crs: CRS | None) -> str | None:
    """Short name of a CRS, ``EPSG:25833`` where it has an EPSG code."""
    if crs is None:
        return None
    epsg = crs.to_epsg()
    return f"EPSG:{epsg}" if epsg else crs.to_string()


def utm_crs(lon: float, lat: float) -> CRS:
    """The WGS 84 / UTM zone CRS of a point (EPSG 326xx north of the equator, 327xx south), by the UTM grid's rule.

    The zones come from PROJ's database (pyproj ``query_utm_crs_info``: the UTM systems whose area of use holds
    the point, which also says where UTM ends: beyond 84°N and 80°S there is none). PROJ's areas of use are the
    plain 6° bands, so the grid's two exceptions are applied here, as the UTM / MGRS grid defines them and
    national mapping uses them: zone 32 reaches west to 3°E over south-west Norway (56°-64°N: Bergen is 32V,
    not 31V), and Svalbard (72°-84°N, 0°-42°E) has zones 31, 33, 35 and 37 only (9°-21°E is 33X).
    On a zone boundary the eastern zone is taken.
    """
    from pyproj.aoi import AreaOfInterest
    from pyproj.database import query_utm_crs_info

    lon = float(wrap_deg(lon))
    lat = float(lat)
    base = 32600 if lat >= 0 else 32700
    infos = query_utm_crs_info(datum_name="WGS 84", area_of_interest=AreaOfInterest(lon, lat, lon, lat))
    zones = sorted(int(i.code) - base for i in infos if i.auth_name == "EPSG" and 1 <= int(i.code) - base <= 60)
    if not zones:
        raise CRSError(f"no UTM zone at latitude {lat:g}, longitude {lon:g} (UTM covers 80°S to 84°N); "
                       "pass a metric CRS with --crs")
    zone = int((lon + 180.0) // 6.0) % 60 + 1
    if zone not in zones:  # PROJ's bands include both edges; the formula's zone is one of them elsewhere
        zone = zones[-1]
    if 56.0 <= lat < 64.0 and 3.0 <= lon < 12.0:
        zone = 32
    elif 72.0 <= lat < 84.0 and 0.0 <= lon < 42.0:
        zone = 31 if lon < 9.0 else 33 if lon < 21.0 else 35 if lon < 33.0 else 37
    return CRS.from_epsg(base + zone)


def wgs84_box_in(crs: CRS, w: float, s: float, e: float, n: float) -> tuple[float, float, float, float] | None:
    """The box W,S,E,N (degrees) in ``crs`` (densified edges), or None where it is no WGS84 box or does not
    map there (a swapped latitude beyond 90, a zone far from the data)."""
    import math

    if not (-180 <= w < e <= 180 and -90 <= s < n <= 90):
        return None
    try:
        box = from_wgs84(crs).transform_bounds(w, s, e, n, densify_pts=21, errcheck=True)
    except Exception:  # noqa: BLE001 - pyproj raises ProjError or returns inf, depending on the projection
        return None
    return tuple(float(v) for v in box) if all(math.isfinite(v) for v in box) else None  # type: ignore


def wgs84_point_in(crs: CRS, lat: float, lon: float) -> tuple[float, float] | None:
    """The point (lat, lon) in ``crs``, or None where it is no WGS84 point or does not map there."""
    import math

    if not (-90 <= lat <= 90 and -180 <= lon <= 180):
        return None
    try:
        x, y = from_wgs84(crs).transform(lon, lat, errcheck=True)
    except Exception:  # noqa: BLE001 - pyproj raises ProjError or returns inf, depending on the projection
        return None
    return (float(x), float(y)) if math.isfinite(x) and math.isfinite(y) else None


def swapped_note(flag: str, order: str, swapped: str) -> str:
    """The hint added to a "misses the data" error when the other order would hit it."""
    return f"; with latitude and longitude the other way round ({flag} {swapped}) it would: {flag} is {order}"


def to_wgs84(crs: CRS) -> Transformer:
    return Transformer.from_crs(crs, "EPSG:4326", always_xy=True)


def from_wgs84(crs: CRS) -> Transformer:
    return Transformer.from_crs("EPSG:4326", crs, always_xy=True)
