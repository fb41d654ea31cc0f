"""``citygeo info``: what a city model file holds, as a person or a script wants to read it."""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Any

from pyproj import CRS

from citygeo.city import skipped_note
from citygeo.crs import check_extent, compound_label, crs_label, to_wgs84
from citygeo.errors import SourceError
from citygeo.load import load_city


def file_info(path: str | Path, crs: str | CRS | None = None) -> dict[str, Any]:
    """What a city model file holds: format, version, CRS, counts, extent and what was skipped and why.

    Parameters
    ----------
    path : str or Path
        Any file :func:`citygeo.load_city` reads.
    crs : str or pyproj.CRS, optional
        The file's CRS where it declares none (e.g. ``EPSG:28992``).

    Returns
    -------
    dict
        ``format``, ``version``, ``crs`` (``EPSG:25833``, None when the file declares none; a compound CRS is
        named whole, ``EPSG:7415``), ``crs_horizontal`` (the plane citygeo works in: ``EPSG:28992`` for
        EPSG:7415; equal to ``crs`` otherwise), ``crs_vertical`` (the height system, or None), ``buildings``,
        ``building_parts``, ``polygons``, ``facets``, ``extent`` (model CRS), ``extent_wsen`` (WGS84 W, S, E, N;
        ``extent_wgs84`` is its older name), ``skipped`` and ``repaired`` (counts per reason).

    Raises
    ------
    CityGeoError
        The file cannot be read, or yields no building (the message says what was skipped).
    """
    t0 = time.perf_counter()
    city = load_city(path, crs=crs)
    src = city.sources[0]
    if not city.buildings:
        raise SourceError(path, f"no buildings found{skipped_note(src.skipped)}")
    extent = [round(v, 3) for v in city.extent()] if city.buildings else None
    check_extent(city.crs, extent, str(path))  # e.g. EPSG:4326 declared on metre coordinates
    extent_wgs84 = None
    if extent and city.crs is not None:
        tr = to_wgs84(city.crs)
        lons, lats = tr.transform([extent[0], extent[2], extent[0], extent[2]],
                                  [extent[1], extent[1], extent[3], extent[3]])
        extent_wgs84 = [round(min(lons), 7), round(min(lats), 7), round(max(lons), 7), round(max(lats), 7)]
    whole = compound_label(crs if crs is not None else src.crs_name, city.crs)
    vertical = None
    if whole is not None:
        from citygeo.crs import declared_crs

        vertical = next((crs_label(c) for c in declared_crs(whole).sub_crs_list if c.is_vertical), None)
    return {
        "path": str(path),
        "format": src.format,
        "version": src.version,
        "crs": whole or crs_label(city.crs),
        "crs_horizontal": crs_label(city.crs),
        "crs_vertical": vertical,
        "crs_name": src.crs_name,
        "buildings": len(city.buildings),
        "building_parts": int(src.counts.get("building_parts", 0)),
        "polygons": int(src.counts.get("polygons", 0)),
        "facets": city.n_facets,
        "triangles": len(city.triangles),
        "extent": extent,
        "extent_wgs84": extent_wgs84,  # W,S,E,N; the older name of extent_wsen
        "extent_wsen": extent_wgs84,
        "counts": src.counts,
        "skipped": src.skipped,
        "repaired": src.repaired,
        "seconds": round(time.perf_counter() - t0, 3),
    }


def format_info(info: dict[str, Any]) -> str:
    lines = [
        f"{info['path']}",
        f"  format      {info['format']} {info['version'] or ''}".rstrip(),
        f"  CRS         {info['crs'] or 'none declared (pass --crs)'}"
        + (f" ({info['crs_horizontal']} + {info['crs_vertical']} heights)" if info.get("crs_vertical") else ""),
        f"  buildings   {info['buildings']} ({info['building_parts']} building parts merged in)",
        f"  polygons    {info['polygons']} -> {info['facets']} facets, {info['triangles']} triangles",
    ]
    if info["extent"]:
        e = info["extent"]
        lines.append(f"  extent      x {e[0]:.1f} .. {e[2]:.1f}, y {e[1]:.1f} .. {e[3]:.1f} "
                     f"({e[2] - e[0]:.0f} x {e[3] - e[1]:.0f} m)")
    if info["extent_wgs84"]:
        w = info["extent_wgs84"]
        lines.append(f"  WGS84       lon {w[0]:.5f} .. {w[2]:.5f}, lat {w[1]:.5f} .. {w[3]:.5f}")
    skipped = info["skipped"] or {}
    lines.append("  skipped     " + (", ".join(f"{k}: {v}" for k, v in sorted(skipped.items())) or "nothing"))
    if info["repaired"]:
        lines.append("  repaired    " + ", ".join(f"{k}: {v}" for k, v in sorted(info["repaired"].items())))
    return "\n".join(lines)


def info_report(path: str | Path, as_json: bool = False, crs: str | None = None) -> str:
    info = file_info(path, crs=crs)
    return json.dumps(info, indent=2) if as_json else format_info(info)
