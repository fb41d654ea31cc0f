"""Loaders: every supported city-model format read into one :class:`citygeo.city.City`.

=================  ==========================================  =========================================
format             files                                       module
=================  ==========================================  =========================================
CityGML 1.0-3.0    ``.gml``, ``.gml.gz``, ``.xml``             :mod:`citygeo.sources.citygml`
CityJSON 1.1/2.0   ``.city.json``, ``.json``, ``.json.gz``,    :mod:`citygeo.sources.cityjson`
                   ``.city.jsonl`` (CityJSONSeq)
OBJ                ``.obj``, ``.obj.gz`` (+ ``.mtl``)          :mod:`citygeo.sources.obj`
OpenStreetMap      ``.osm``, ``.osm.bz2``, ``.osm.pbf``        :mod:`citygeo.sources.osm` + extrusion
footprints         ``.geojson``, ``.gpkg``, ``.parquet``,      :mod:`citygeo.sources.footprints`
                   ``.shp``                                    + extrusion
=================  ==========================================  =========================================

OSM and footprint files are extruded to LoD1 on the fly (:mod:`citygeo.extrude`); ``citygeo extrude``
writes the same result to a CityJSON file once, to be reused.
"""

from __future__ import annotations

from pathlib import Path

from pyproj import CRS

from citygeo.city import City
from citygeo.errors import SourceError

FOOTPRINT_SUFFIXES = (".geojson", ".gpkg", ".parquet", ".geoparquet", ".shp", ".fgb")


def detect_format(path: str | Path) -> str:
    """One of ``citygml``, ``cityjson``, ``obj``, ``osm``, ``footprints`` from the file name."""
    name = Path(path).name.lower()
    for suffix in (".gz", ".bz2"):
        if name.endswith(suffix) and not name.endswith((".osm.bz2", ".osm.gz")):
            name = name[: -len(suffix)]
    if name.endswith((".gml", ".xml", ".citygml")):
        return "citygml"
    if name.endswith((".json", ".jsonl", ".cityjson")):
        return "cityjson"
    if name.endswith(".obj"):
        return "obj"
    if name.endswith((".osm", ".osm.bz2", ".osm.gz", ".pbf", ".o5m")):
        return "osm"
    if name.endswith(FOOTPRINT_SUFFIXES):
        return "footprints"
    raise SourceError(path, "unknown file type; supported: CityGML (.gml[.gz]), CityJSON (.city.json, "
                            ".city.jsonl), OBJ (.obj), OSM (.osm, .osm.bz2, .osm.pbf), footprints "
                            "(.geojson, .gpkg, .parquet, .shp)")


def is_footprint_source(path: str | Path) -> bool:
    return detect_format(path) in ("osm", "footprints")


def load_city(path: str | Path, crs: str | CRS | None = None) -> City:
    """Load any supported file; OSM and footprint files are extruded (to ``crs``, default local UTM)."""
    path = Path(path)
    if not path.is_file():
        raise SourceError(path, "no such file")
    fmt = detect_format(path)
    if fmt == "citygml":
        from citygeo.sources.citygml import load_citygml

        return load_citygml(path, crs=crs)
    if fmt == "cityjson":
        from citygeo.sources.cityjson import load_cityjson

        return load_cityjson(path, crs=crs)
    if fmt == "obj":
        from citygeo.sources.obj import load_obj

        return load_obj(path, crs=crs)
    from citygeo.extrude import extrude

    if fmt == "osm":
        from citygeo.sources.osm import read_osm_buildings

        gdf = read_osm_buildings(path)
    else:
        from citygeo.sources.footprints import read_footprints

        gdf = read_footprints(path)
    return extrude(gdf, crs=crs, source_path=str(path))
