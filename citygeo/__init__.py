"""citygeo: camera geo-localization from city geometry alone (the city-model layer).

The stage functions of the city-model layer, under their real names (each imported on first use)::

    import citygeo
    city = citygeo.load_city(citygeo.SAMPLE)              # CityGML / CityJSON / OBJ / OSM / footprints
    meta = citygeo.build_aoi([citygeo.SAMPLE], "aoi", center_xy=citygeo.SAMPLE_CENTER_XY, size_m=(20, 20),
                             options=citygeo.GridOptions(step=10, yaw_step=45))
    bundle = citygeo.read_bundle("aoi")

Rendering and learning are the packages above this one (layers go one way: citygeo <- render <- learn):
:mod:`render` exports ``render_aoi``, ``contact_sheet``, ``open_dataset`` ...; :mod:`learn` exports
``train_run``, ``evaluate_run``, ``make_map``, ``export_run`` .... The walkthrough is docs/api.md.
"""

from __future__ import annotations

from citygeo.lazy import lazy_exports
from citygeo.settings import BERLIN_SAMPLE as SAMPLE
from citygeo.settings import SAMPLE_CENTER_LATLON, SAMPLE_CENTER_XY

EXPORTS: dict[str, tuple[str, str]] = {
    "__version__": ("citygeo.lazy", "VERSION"),
    "load_city": ("citygeo.load", "load_city"),
    "file_info": ("citygeo.info", "file_info"),
    "build_aoi": ("citygeo.aoi", "build_aoi"),
    "GridOptions": ("citygeo.aoi", "GridOptions"),
    "free_space_poses": ("citygeo.queries", "free_space_poses"),
    "write_poses": ("citygeo.queries", "write_poses"),
    "read_bundle": ("citygeo.bundle", "read_bundle"),
    "make_tiles": ("citygeo.tiles", "make_tiles"),
    "read_tiles": ("citygeo.tiles", "read_tiles"),
    "write_cityjson": ("citygeo.cityjson_write", "write_cityjson"),
    "write_glb": ("citygeo.cityjson_write", "write_glb"),
    "heading_from_yaw": ("citygeo.angles", "heading_from_yaw"),
    "City": ("citygeo.city", "City"),
    "Bundle": ("citygeo.bundle", "Bundle"),
    "CityGeoError": ("citygeo.errors", "CityGeoError"),
}
__all__ = ["SAMPLE", "SAMPLE_CENTER_XY", "SAMPLE_CENTER_LATLON", *EXPORTS]
__getattr__, __dir__ = lazy_exports(__name__, EXPORTS)
