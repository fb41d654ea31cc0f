"""CRS names as city models write them."""

from __future__ import annotations

import pytest

from citygeo.crs import crs_label, parse_crs, utm_crs
from citygeo.errors import CRSError


@pytest.mark.parametrize("name", [
    "EPSG:25833",
    "urn:ogc:def:crs:EPSG::25833",
    "urn:ogc:def:crs,crs:EPSG:6.12:25833,crs:EPSG:6.12:5783",
    "http://www.opengis.net/def/crs/EPSG/0/25833",
    "https://www.opengis.net/def/crs/EPSG/0/25833",
    25833,
])
def test_parse_berlin_crs(name):
    assert crs_label(parse_crs(name)) == "EPSG:25833"


def test_compound_keeps_horizontal():
    assert crs_label(parse_crs("https://www.opengis.net/def/crs/EPSG/0/7415")) == "EPSG:28992"


def test_unknown_crs_has_a_hint():
    with pytest.raises(CRSError, match="--crs"):
        parse_crs("EPSG:999999")
    with pytest.raises(CRSError):
        parse_crs("not a crs at all")
    assert parse_crs(None) is None and parse_crs("") is None


def test_utm_zones():
    assert utm_crs(13.39, 52.51).to_epsg() == 32633
    assert utm_crs(24.94, 60.17).to_epsg() == 32635
    assert utm_crs(151.2, -33.9).to_epsg() == 32756


@pytest.mark.parametrize("place, lon, lat, epsg", [
    ("Bergen (32V, not 31V)", 5.32, 60.39, 32632),
    ("Stavanger (32V)", 5.73, 58.97, 32632),
    ("Oslo (32V, the plain band)", 10.75, 59.91, 32632),
    ("Aberdeen (30U, south of the exception)", -2.1, 57.15, 32630),
    ("Shetland, Lerwick (30V, west of 3E)", -1.14, 60.15, 32630),
    ("Ny-Alesund, Svalbard (33X, not 32X)", 11.93, 78.92, 32633),
    ("Longyearbyen, Svalbard (33X)", 15.63, 78.22, 32633),
    ("Svalbard at 2E (31X)", 2.0, 79.0, 32631),
    ("Nordaustlandet, Svalbard (35X, not 34X)", 22.0, 79.5, 32635),
    ("Kvitoya, Svalbard (35X, not 36X)", 32.0, 80.1, 32635),
    ("Franz Josef Land (37X)", 40.0, 80.5, 32637),
    ("Tromso (34W: Svalbard's rule starts at 72N)", 18.96, 69.65, 32634),
    ("Sydney (56H)", 151.2, -33.9, 32756),
    ("on the 12E boundary: the eastern zone", 12.0, 50.0, 32633),
    ("the equator: north", 10.0, 0.0, 32632),
    ("the antimeridian", 180.0, 10.0, 32601),
])
def test_utm_zone_exceptions(place, lon, lat, epsg):
    """The UTM grid's Norway and Svalbard exceptions, which PROJ's plain 6-degree areas of use do not hold."""
    from pyproj.aoi import AreaOfInterest
    from pyproj.database import query_utm_crs_info

    assert utm_crs(lon, lat).to_epsg() == epsg, place
    if place.startswith("Bergen"):  # what pyproj alone answers there: the exception is ours
        codes = [i.code for i in query_utm_crs_info(datum_name="WGS 84",
                                                    area_of_interest=AreaOfInterest(lon, lat, lon, lat))]
        assert codes == ["32631"]


def test_no_utm_zone_near_the_poles():
    with pytest.raises(CRSError, match="no UTM zone at latitude 85"):
        utm_crs(10.0, 85.0)


def test_sample_center_latlon_is_the_xy_centre():
    """The sample's WGS84 centre, as docs and scripts repeat it, is the metric centre to 10 m (4 decimals)."""
    from pyproj import Transformer

    from citygeo.settings import SAMPLE_CENTER_LATLON, SAMPLE_CENTER_XY

    x, y = Transformer.from_crs(4326, 25833, always_xy=True).transform(SAMPLE_CENTER_LATLON[1], SAMPLE_CENTER_LATLON[0])
    assert abs(x - SAMPLE_CENTER_XY[0]) < 10 and abs(y - SAMPLE_CENTER_XY[1]) < 10


def test_compound_named_whole():
    from citygeo.crs import compound_label

    rd = parse_crs("EPSG:7415")
    assert compound_label("https://www.opengis.net/def/crs/EPSG/0/7415", rd) == "EPSG:7415"
    urn = "urn:ogc:def:crs,crs:EPSG:6.12:25833,crs:EPSG:6.12:5783"
    assert compound_label(urn, parse_crs(urn)) == "EPSG:5556"  # ETRS89 / UTM 33N + DHHN92, one EPSG code
    assert compound_label("EPSG:25833", parse_crs("EPSG:25833")) is None  # not compound: the plain label stands


def test_docs_repeat_the_sample_center_constant():
    from pathlib import Path

    from citygeo.settings import SAMPLE_CENTER_LATLON

    readme = (Path(__file__).resolve().parents[1] / "README.md").read_text()
    assert f"--center {SAMPLE_CENTER_LATLON[0]},{SAMPLE_CENTER_LATLON[1]}" in readme
