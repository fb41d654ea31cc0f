"""Building footprints from GeoJSON, GeoPackage, Shapefile or GeoParquet (geopandas + pyogrio).

:func:`read_footprints` returns the same columns as :func:`citygeo.sources.osm.read_osm_buildings`
(``osm_type``, ``osm_id``, ``kind`` and the height tags of :data:`~citygeo.sources.osm.TAG_KEYS`, ``None``
where the file lacks them) plus every other attribute column of the file, in the file's own CRS.

* ``kind`` is ``building:part`` where a ``building:part`` column holds a value other than ``no``.
* ``osm_type`` / ``osm_id`` come from an ``@id`` or ``id`` column written as ``way/123`` (Overpass and
  osmium exports do this) or from ``osm_type`` / ``osm_id`` columns; otherwise ``osm_type`` is ``feature``
  and ``osm_id`` the row number.
* Height values may be numbers or OSM-style strings (``"12 m"``); :mod:`citygeo.extrude` parses both.
* Invalid polygons (self-intersecting rings) are repaired with :func:`shapely.make_valid` and counted in
  ``gdf.attrs['repaired']``; missing, non-polygonal and degenerate geometries (fewer than 3 distinct
  points, zero area) are dropped and counted in ``gdf.attrs['skipped']``.
* A file without a CRS needs ``crs=`` (the CLI's ``--crs``); otherwise :class:`~citygeo.errors.CRSError`.
  GeoJSON files without a ``crs`` member are WGS84 by RFC 7946.
"""

from __future__ import annotations

import re
from collections import Counter
from pathlib import Path
from typing import Any

import geopandas as gpd
import pandas as pd
import pyogrio
from pyproj import CRS

from citygeo.crs import CRS_HINT, parse_crs
from citygeo.errors import CRSError, SourceError
from citygeo.sources.osm import TAG_KEYS, is_part, repair

_OSM_REF = re.compile(r"^\s*(node|way|relation|[nwr])\s*/\s*(\d+)\s*$")
_TYPE = {"n": "node", "w": "way", "r": "relation"}

PARQUET_SUFFIXES = (".parquet", ".geoparquet")


def _osm_ref(value: Any) -> tuple[str, int] | None:
    if not isinstance(value, str):
        return None
    m = _OSM_REF.match(value)
    if not m:
        return None
    t = m.group(1)
    return _TYPE.get(t, t), int(m.group(2))


def _tag(value: Any) -> Any:
    """A tag cell as OSM would have it: ``None`` for missing / NaN, numbers kept, strings stripped."""
    if value is None:
        return None
    if isinstance(value, float) and value != value:
        return None
    if isinstance(value, str):
        value = value.strip()
        return value or None
    return value


def read_footprints(path: str | Path, layer: str | int | None = None,
                    crs: str | CRS | None = None) -> gpd.GeoDataFrame:
    """Footprint polygons and their tags from a vector file (see the module docstring).

    ``crs`` is only used when the file declares no CRS.
    """
    path = Path(path)
    if not path.exists():
        raise SourceError(path, "no such file")
    try:
        if path.suffix.lower() in PARQUET_SUFFIXES:
            gdf = gpd.read_parquet(path)
        else:
            gdf = pyogrio.read_dataframe(path, layer=layer, on_invalid="ignore")
    except (pyogrio.errors.DataSourceError, pyogrio.errors.DataLayerError, ValueError, OSError) as exc:
        raise SourceError(path, f"cannot read footprints: {exc}") from exc
    if not isinstance(gdf, gpd.GeoDataFrame) or gdf.geometry is None:
        raise SourceError(path, "no geometry column")
    if gdf.crs is None:
        if crs is None:
            raise CRSError(f"{path}: the file declares no coordinate reference system; {CRS_HINT}")
        gdf = gdf.set_crs(parse_crs(crs))

    skipped: Counter[str] = Counter()
    repaired: Counter[str] = Counter()
    geoms = []
    keep = []
    for g in gdf.geometry.values:
        if g is None or g.is_empty:
            skipped["no_geometry"] += 1
            keep.append(False)
            continue
        if g.geom_type not in ("Polygon", "MultiPolygon"):
            skipped["not_polygonal"] += 1
            keep.append(False)
            continue
        fixed, was_repaired = repair(g)
        if fixed is None:
            skipped["degenerate_polygon"] += 1
            keep.append(False)
            continue
        repaired["invalid_polygon_repaired"] += was_repaired
        geoms.append(fixed)
        keep.append(True)
    src = pd.DataFrame(gdf.drop(columns=gdf.geometry.name)).loc[keep].reset_index(drop=True)

    out = pd.DataFrame(index=src.index)
    refs = None
    for col in ("@id", "id"):
        if col in src.columns:
            parsed = [_osm_ref(v) for v in src[col]]
            if parsed and all(p is not None for p in parsed):
                refs = parsed
                break
    if refs is not None:
        out["osm_type"] = [r[0] for r in refs]  # type: ignore[index]
        out["osm_id"] = [r[1] for r in refs]  # type: ignore[index]
    elif "osm_type" in src.columns and "osm_id" in src.columns:
        out["osm_type"] = src["osm_type"].astype(str).to_numpy()
        out["osm_id"] = pd.to_numeric(src["osm_id"], errors="coerce").fillna(-1).astype("int64").to_numpy()
    else:
        out["osm_type"] = "feature"
        out["osm_id"] = src.index.to_numpy()
    out["osm_id"] = out["osm_id"].astype("int64")
    for key in TAG_KEYS:
        out[key] = [_tag(v) for v in src[key]] if key in src.columns else None
    out["kind"] = ["building:part" if is_part({"building:part": v} if isinstance(v, str) else {}) else
                   "building" for v in out["building:part"]]
    rest = [c for c in src.columns if c not in out.columns and c not in ("@id",)]
    out = pd.concat([out, src[rest]], axis=1)
    result = gpd.GeoDataFrame(out, geometry=gpd.GeoSeries(geoms, index=out.index), crs=gdf.crs)
    result.attrs["source"] = str(path)
    result.attrs["format"] = "footprints"
    result.attrs["skipped"] = {k: v for k, v in skipped.items() if v}
    result.attrs["repaired"] = {k: v for k, v in repaired.items() if v}
    result.attrs["counts"] = {"features": len(gdf), "rows": len(result),
                              "parts": int((result["kind"] == "building:part").sum())}
    return result
