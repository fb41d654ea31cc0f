"""``citygeo extrude``: OSM or footprint files read, extruded and written as CityJSON 2.0 (and GLB)."""

from __future__ import annotations

import time
from collections import Counter
from pathlib import Path
from typing import Any

import geopandas as gpd
import numpy as np
import pandas as pd

from citygeo.cityjson_write import CITYJSON_FILE, GLB_FILE, write_cityjson, write_glb
from citygeo.crs import crs_label, parse_crs
from citygeo.errors import CityGeoError
from citygeo.extrude.heights import HeightRules
from citygeo.extrude.solids import choose_crs, extrude, watertight
from citygeo.io import check_output_file
from citygeo.sources import read_footprint_file

OSM_SUFFIXES = (".osm", ".pbf", ".o5m", ".opl", ".osc")
MODEL_SUFFIXES = (".gml", ".xml", ".citygml", ".obj", ".city.json", ".cityjson", ".jsonl")  # not extruded


# -- command -------------------------------------------------------------------------------------------
def is_osm_file(path: Path) -> bool:
    """Whether libosmium reads the file (``.osm``, ``.osm.pbf``, ``.osm.bz2`` ...)."""
    name = path.name.lower()
    return any(name.endswith(s + comp) for s in OSM_SUFFIXES for comp in ("", ".bz2", ".gz"))


def read_buildings(path: Path, crs: str | None = None) -> gpd.GeoDataFrame:
    """OSM buildings or footprints (:func:`citygeo.sources.read_footprint_file`)."""
    return read_footprint_file(path, crs=crs)


def _combine(frames: list[gpd.GeoDataFrame], crs: str | None) -> gpd.GeoDataFrame:
    if len(frames) == 1:
        return frames[0]
    target = parse_crs(crs) if crs else None
    if target is None:
        crss = {f.crs.to_wkt() if f.crs is not None else None for f in frames}
        if len(crss) == 1 and frames[0].crs is not None and frames[0].crs.is_projected:
            target = frames[0].crs
        else:
            target = choose_crs(pd.concat([f.to_crs("EPSG:4326") for f in frames], ignore_index=True))  # type: ignore[arg-type]
    out = gpd.GeoDataFrame(pd.concat([f.to_crs(target) for f in frames], ignore_index=True), crs=target)
    osm = out["osm_type"].isin(["way", "relation"]) if "osm_type" in out.columns else None
    dup = np.zeros(len(out), bool)
    if osm is not None:
        dup = (out.duplicated(subset=["osm_type", "osm_id"]) & osm).to_numpy()
        out = out.loc[~dup].reset_index(drop=True)
    merged: dict[str, Counter] = {"skipped": Counter(), "repaired": Counter(), "counts": Counter()}
    for f in frames:
        for k in merged:
            merged[k].update(f.attrs.get(k) or {})
    if dup.any():
        merged["skipped"]["duplicate_across_sources"] += int(dup.sum())
    out.attrs.update({k: dict(v) for k, v in merged.items()})
    out.attrs["format"] = "+".join(sorted({str(f.attrs.get("format", "footprints")) for f in frames}))
    return out


def extrude_files(sources: list[Path], output: Path, crs: str | None = None, glb: Path | None = None,
         rules: HeightRules | None = None, lod: str = "1") -> dict[str, Any]:
    """``citygeo extrude``: read OSM / footprint files, extrude, write CityJSON 2.0 (and GLB).

    Returns a summary: sources, output paths, CRS, counts, what was skipped or repaired, how many
    heights each rule gave and how many buildings are watertight.
    """
    t0 = time.perf_counter()
    sources = [Path(s) for s in sources]
    if not sources:
        raise CityGeoError("no input files")
    target = check_output_file(output, CITYJSON_FILE, sources)
    glb_target = None if glb is None else check_output_file(glb, GLB_FILE, sources)
    if glb_target == target:
        raise CityGeoError(f"--glb {glb}: is the CityJSON output -o {output}; give another file name")
    frames = [read_buildings(s, crs) for s in sources]
    gdf = _combine(frames, crs)
    city = extrude(gdf, crs, rules, ";".join(str(s) for s in sources))
    write_cityjson(city, target, lod=lod)
    if glb_target is not None:
        write_glb(city, glb_target)
    info = city.sources[0]
    tight = watertight(city)
    return {
        "sources": [str(s) for s in sources],
        "output": str(output),
        "glb": str(glb) if glb is not None else None,
        "crs": crs_label(city.crs),
        "buildings": len(city.buildings),
        "building_parts": int(sum(b.parts for b in city.buildings)),
        "facets": city.n_facets,
        "triangles": int(len(city.triangles)),
        "counts": {k: v for k, v in info.counts.items() if not k.startswith("height_rule:")},
        "skipped": dict(info.skipped),
        "repaired": dict(info.repaired),
        "height_rules": {k.split(":", 1)[1]: v for k, v in info.counts.items()
                         if k.startswith("height_rule:")},
        "watertight": {"yes": int(tight.sum()), "no": int((~tight).sum())},
        "seconds": round(time.perf_counter() - t0, 2),
    }
