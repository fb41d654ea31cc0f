"""``load_city``: any supported city-model file read into one :class:`citygeo.city.City`.

3D formats (CityGML, CityJSON, OBJ) are read by their :mod:`citygeo.sources` module; OSM and footprint
files are read by :func:`citygeo.sources.read_footprint_file` and extruded to LoD1 by :mod:`citygeo.extrude`.
This sits above both, so neither imports the other's way round.
"""

from __future__ import annotations

from pathlib import Path

from pyproj import CRS

from citygeo.city import City
from citygeo.errors import SourceError
from citygeo.extrude import extrude
from citygeo.sources import detect_format, read_footprint_file
from citygeo.sources.citygml import load_citygml
from citygeo.sources.cityjson import load_cityjson
from citygeo.sources.obj import load_obj


def load_city(path: str | Path, crs: str | CRS | None = None) -> City:
    """Load a city model file of any supported format into a :class:`citygeo.City`.

    CityGML 1.0/2.0/3.0, CityJSON and OBJ are read as they are; OSM (.osm, .osm.bz2, .osm.pbf) and footprint
    files (.geojson, .gpkg, .parquet) are extruded to LoD1 blocks (heights by the Simple 3D Buildings rules).

    Parameters
    ----------
    path : str or Path
        The file (gzip-compressed files are read as they are).
    crs : str or pyproj.CRS, optional
        The file's CRS where it declares none (overrides a declared one); for OSM and footprints the metric
        CRS they are extruded to (default: the local UTM zone).

    Returns
    -------
    City
        Buildings with their polygons (facets) in a metric CRS, and what was skipped or repaired and why.

    Raises
    ------
    CityGeoError
        The file is missing, of an unknown format, malformed or truncated, holds no building, or its CRS is
        missing, geographic or unknown (one line naming the file and the problem).
    """
    path = Path(path)
    if not path.is_file():
        raise SourceError(path, "no such file")
    fmt = detect_format(path)
    if fmt == "citygml":
        return load_citygml(path, crs=crs)
    if fmt == "cityjson":
        return load_cityjson(path, crs=crs)
    if fmt == "obj":
        return load_obj(path, crs=crs)
    return extrude(read_footprint_file(path), crs=crs, source_path=str(path))
