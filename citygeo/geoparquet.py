"""GeoParquet as citygeo writes it: one geometry encoding (WKB) and the GIS heading beside the yaw.

* **Encoding.** Every GeoParquet file (``buildings.parquet``, the bundle's and the dataset's
  ``poses.parquet``) stores its geometry as WKB, geopandas' default and the encoding of GeoParquet 1.0:
  GDAL before 3.8 (and so many QGIS installs) cannot read GeoParquet 1.1's native ``point`` encoding.
  The points of a pose table are two float columns (``x``, ``y``) anyway, so nothing is gained from the
  native encoding; WKB costs 21 bytes a point before compression.
* **Heading.** ``yaw_deg`` is the camera's direction counter-clockwise from east (the maths convention the
  renderer uses); ``heading_deg`` is the same direction clockwise from north (the GIS / compass convention):
  ``heading = (90 - yaw) mod 360`` (:func:`citygeo.angles.heading_from_yaw`).
* **Prediction tables** (:func:`prediction_frame`: ``citygeo eval``'s and ``citygeo locate``'s
  ``predictions.parquet``): a point geometry at the answer (``pred_x``, ``pred_y``) in the AOI's CRS, and for
  every position of a row (the truth ``x, y``, the network's ``prior_x, prior_y``, the answer
  ``pred_x, pred_y``) its WGS84 ``lat, lon`` (``prior_lat`` ...) and beside every yaw its heading.
* **GeoPackage** (:func:`write_gpkg`, ``--format gpkg``): the same table through pyogrio, for GIS users whose
  GDAL has no Parquet driver; written beside the GeoParquet file (same name, ``.gpkg``, one layer named
  after the file), which stays the file later stages read. A prediction table's GeoPackage has two layers:
  ``answers`` (the points) and ``view_cones`` (:func:`view_cones`: each answer's field of view as a polygon
  to :data:`CONE_RANGE_M`).
* **Other tables with positions** (an index's ``database/views.parquet``, ``calibration/answers.parquet``):
  :func:`write_points`, GeoParquet with a point at ``x, y`` (or ``pred_x, pred_y``) and the CRS.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from citygeo.angles import heading_from_yaw

ENCODING = "WKB"
TABLE_FORMATS = ("parquet", "gpkg")
CONE_RANGE_M = 50.0
"""How far a view cone of a prediction's GeoPackage reaches (metres)."""
POSITION_PREFIXES = ("", "prior_", "network_", "pred_")
"""Column prefixes of the positions a pose or prediction row may hold: truth, network prior (``citygeo eval``),
the network's answer (``citygeo locate``), answer."""


def with_heading(table: Any, yaw: str = "yaw_deg", heading: str = "heading_deg") -> Any:
    """``table`` with column ``heading`` (from column ``yaw``) right after ``yaw``; replaced if present."""
    if yaw not in table.columns:
        return table
    table = table.drop(columns=heading) if heading in table.columns else table.copy()
    table.insert(table.columns.get_loc(yaw) + 1, heading, heading_from_yaw(table[yaw].to_numpy()))
    return table


def write_geoparquet(frame: Any, path: str | Path) -> None:
    """Write a GeoDataFrame as GeoParquet with WKB geometry (the one encoding citygeo uses)."""
    frame.to_parquet(path, geometry_encoding=ENCODING.lower())


def points_frame(table: Any, crs: Any, x: str = "x", y: str = "y") -> Any:
    """``table`` as a GeoDataFrame in ``crs`` with a point geometry at its ``x``, ``y`` columns (NaN: empty)."""
    import geopandas as gpd
    import shapely

    from citygeo.crs import parse_crs

    table = table.drop(columns=[c for c in ("geometry",) if c in table.columns])
    xs, ys = table[x].to_numpy(np.float64), table[y].to_numpy(np.float64)
    ok = np.isfinite(xs) & np.isfinite(ys)
    points = np.full(len(table), None, dtype=object)
    points[ok] = shapely.points(xs[ok], ys[ok])
    return gpd.GeoDataFrame(table, geometry=gpd.GeoSeries(points, index=table.index), crs=parse_crs(crs))


def write_points(table: Any, path: str | Path, crs: Any, x: str = "x", y: str = "y") -> None:
    """Write ``table`` as GeoParquet with a point at ``x``, ``y`` in ``crs`` (:func:`points_frame`), atomically."""
    from citygeo.io import atomic_path

    with atomic_path(path) as tmp:
        write_geoparquet(points_frame(table, crs, x, y), tmp)


def view_cones(frame: Any, fov_deg: float | None = None, range_m: float = CONE_RANGE_M, prefix: str = "pred_") -> Any:
    """Each row's field of view as a polygon (a sector of ``range_m`` metres) from ``<prefix>x, <prefix>y`` along
    ``<prefix>yaw_deg``, in ``frame``'s CRS; the field of view is the row's ``<prefix>fov_deg`` where it has
    one, else ``fov_deg``. Rows without a position get no cone."""
    import geopandas as gpd
    import shapely

    x, y = frame[f"{prefix}x"].to_numpy(np.float64), frame[f"{prefix}y"].to_numpy(np.float64)
    yaw = np.radians(frame[f"{prefix}yaw_deg"].to_numpy(np.float64))
    col = f"{prefix}fov_deg"
    fov = frame[col].to_numpy(np.float64) if col in frame.columns else np.full(len(frame), np.nan)
    fov_d = np.where(np.isfinite(fov), fov, np.nan if fov_deg is None else fov_deg)
    fov = np.radians(fov_d)
    t = np.linspace(-0.5, 0.5, 17)
    cones = np.full(len(frame), None, dtype=object)
    for i in np.flatnonzero(np.isfinite(x) & np.isfinite(y) & np.isfinite(yaw) & np.isfinite(fov)):
        a = yaw[i] + fov[i] * t
        ring = np.column_stack([np.r_[x[i], x[i] + range_m * np.cos(a), x[i]],
                                np.r_[y[i], y[i] + range_m * np.sin(a), y[i]]])
        cones[i] = shapely.polygons(ring)
    keep = [c for c in frame.columns if c != frame.geometry.name]
    out = gpd.GeoDataFrame(frame[keep].copy(), geometry=gpd.GeoSeries(cones, index=frame.index), crs=frame.crs)
    out["fov_deg"] = fov_d
    out["range_m"] = float(range_m)
    return out


def with_lat_lon(table: Any, crs: Any, prefixes: tuple[str, ...] = POSITION_PREFIXES) -> Any:
    """``table`` with ``<p>lat``, ``<p>lon`` (WGS84 degrees) right after ``<p>y`` for every prefix ``p`` whose
    ``<p>x``, ``<p>y`` columns it has, and ``<p>heading_deg`` beside every ``<p>yaw_deg``."""
    from citygeo.crs import parse_crs, to_wgs84

    tr = to_wgs84(parse_crs(crs))
    table = table.copy()
    for p in prefixes:
        if f"{p}x" not in table.columns or f"{p}y" not in table.columns:
            continue
        lon, lat = tr.transform(table[f"{p}x"].to_numpy(np.float64), table[f"{p}y"].to_numpy(np.float64))
        table = table.drop(columns=[c for c in (f"{p}lat", f"{p}lon") if c in table.columns])
        at = table.columns.get_loc(f"{p}y") + 1
        table.insert(at, f"{p}lat", np.asarray(lat, np.float64))
        table.insert(at + 1, f"{p}lon", np.asarray(lon, np.float64))
        table = with_heading(table, f"{p}yaw_deg", f"{p}heading_deg")
    return table


def prediction_frame(table: Any, crs: Any) -> Any:
    """A prediction table as geodata (see the module doc): a GeoDataFrame in ``crs`` (a pyproj CRS, WKT or
    ``EPSG:n``) with its point geometry at ``pred_x, pred_y``, lat / lon and headings added."""
    import geopandas as gpd
    import shapely

    from citygeo.crs import parse_crs

    crs = parse_crs(crs)
    table = table.drop(columns=[c for c in ("geometry",) if c in table.columns])
    if crs is not None:  # a frame without a CRS (a synthetic dataset) has no WGS84 position
        table = with_lat_lon(table, crs)
    points = shapely.points(table["pred_x"].to_numpy(np.float64), table["pred_y"].to_numpy(np.float64))
    return gpd.GeoDataFrame(table, geometry=points, crs=crs)


def check_table_format(fmt: str | None) -> str:
    """``parquet`` (the default) or ``gpkg``; anything else is a :class:`~citygeo.errors.CityGeoError`."""
    from citygeo.errors import CityGeoError

    fmt = (fmt or "parquet").lower().lstrip(".")
    if fmt not in TABLE_FORMATS:
        raise CityGeoError(f"unknown table format {fmt!r}; use {' or '.join(TABLE_FORMATS)}")
    return fmt


def write_gpkg(frame: Any, path: str | Path, layer: str | None = None) -> Path:
    """Write a GeoDataFrame as a GeoPackage (pyogrio, one layer: ``layer`` or the file's stem), atomically.

    Nullable integer and boolean columns go as GeoPackage integers and booleans with NULLs."""
    from citygeo.io import atomic_path, replace

    path = Path(path)
    name = layer or path.name.split(".")[0]
    with atomic_path(path) as tmp:
        own = tmp.with_name(tmp.name + ".gpkg")  # GDAL creates the file itself, and wants the suffix
        try:
            frame.to_file(own, driver="GPKG", layer=name, engine="pyogrio")
            replace(own, tmp)
        finally:
            own.unlink(missing_ok=True)
    return path


def write_prediction_gpkg(frame: Any, path: str | Path, fov_deg: float | None = None) -> Path:
    """A prediction table as a GeoPackage of two layers: ``answers`` (its points) and ``view_cones``
    (:func:`view_cones`), atomically."""
    from citygeo.io import atomic_path, replace

    path = Path(path)
    with atomic_path(path) as tmp:
        own = tmp.with_name(tmp.name + ".gpkg")
        try:
            frame.to_file(own, driver="GPKG", layer="answers", engine="pyogrio")
            view_cones(frame, fov_deg).to_file(own, driver="GPKG", layer="view_cones", engine="pyogrio", append=True)
            replace(own, tmp)
        finally:
            own.unlink(missing_ok=True)
    return path


def gpkg_beside(parquet: str | Path, fov_deg: float | None = None) -> Path:
    """The GeoParquet file ``parquet`` also as ``<name>.gpkg`` beside it (:func:`write_gpkg`); returns its path.
    A prediction table (with ``pred_yaw_deg``) gets the layers of :func:`write_prediction_gpkg`, its cones of
    ``fov_deg`` (or each row's ``pred_fov_deg``)."""
    import geopandas as gpd

    from citygeo.io import add_to_marker

    parquet = Path(parquet)
    frame = gpd.read_parquet(parquet)
    if "pred_yaw_deg" in frame.columns and "pred_x" in frame.columns:
        out = write_prediction_gpkg(frame, parquet.with_suffix(".gpkg"), fov_deg)
    else:
        out = write_gpkg(frame, parquet.with_suffix(".gpkg"))
    add_to_marker(out.parent, [out.name])  # the output folder's own file: a rerun may replace it
    return out
