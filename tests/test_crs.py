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
