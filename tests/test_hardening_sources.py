"""Issue 13, items 5 and 6: absurd coordinates, float vertex indices, deep nesting, degrees declared on
metres and the fuzzer's AttributeError, each on a mutation of a real file in tests/data."""

from __future__ import annotations

import copy
import gzip
import json

import numpy as np
import pytest

from citygeo.aoi import GridOptions, build_aoi
from citygeo.bundle import Mesh
from citygeo.errors import CityGeoError, CRSError, SourceError
from citygeo.info import file_info
from citygeo.sources.cityjson import load_cityjson
from pipeline.cli import main as cli

ROTTERDAM = "rotterdam_subset_lod2.city.json.gz"
MOABIT3 = "berlin_moabit_1bldg_citygml3.gml.gz"


@pytest.fixture(scope="module")
def rotterdam(data_dir):
    return json.loads(gzip.decompress((data_dir / ROTTERDAM).read_bytes()))


def write_doc(path, doc):
    path.write_text(json.dumps(doc))
    return path


def first_building(doc):
    return next(o for o in doc["CityObjects"].values() if o["type"] == "Building")


def test_huge_cityjson_vertex_is_skipped_and_counted(rotterdam, data_dir, tmp_path):
    base = file_info(data_dir / ROTTERDAM, crs="EPSG:28992")
    doc = copy.deepcopy(rotterdam)
    used = first_building(doc)["geometry"][0]["boundaries"][0][0][0]
    doc["vertices"][used] = [1e300, doc["vertices"][used][1], doc["vertices"][used][2]]
    path = write_doc(tmp_path / "huge.city.json", doc)
    info = file_info(path, crs="EPSG:28992")  # the file declares none
    assert info["skipped"].get("absurd_coordinate", 0) >= 1
    assert np.isfinite(info["extent"]).all() and np.isfinite(info["extent_wgs84"]).all()
    assert info["polygons"] == base["polygons"]
    x0, y0, x1, y1 = info["extent"]
    build_aoi([path], tmp_path / "aoi", center_xy=((x0 + x1) / 2, (y0 + y1) / 2), size_m=(60.0, 60.0),
              options=GridOptions(preset="demo", yaw_step=90.0, pitch=(0.0,), margin=300.0, crs="EPSG:28992"))
    mesh = Mesh.load(tmp_path / "aoi" / "mesh.npz")
    assert np.isfinite(mesh.vertices).all() and np.abs(mesh.vertices).max() < 1e5


def test_huge_gml_poslist_is_skipped_and_counted(data_dir, tmp_path):
    text = gzip.decompress((data_dir / MOABIT3).read_bytes()).decode()
    i = text.index("<gml:posList")
    j = text.index(">", i) + 1
    bad = text[:j] + "1e308 " + text[j:].split(" ", 1)[1]
    path = tmp_path / "huge.gml"
    path.write_text(bad)
    info = file_info(path)
    assert info["skipped"].get("absurd_coordinate") == 1
    assert np.isfinite(info["extent"]).all()


def test_float_vertex_index_is_not_truncated(rotterdam, tmp_path):
    doc = copy.deepcopy(rotterdam)
    ring = first_building(doc)["geometry"][0]["boundaries"][0][0]
    ring[1] = ring[1] + 0.5
    city = load_cityjson(write_doc(tmp_path / "f.city.json", doc))
    base = load_cityjson(write_doc(tmp_path / "g.city.json", rotterdam))
    src, ref = city.sources[0], base.sources[0]
    assert src.skipped.get("malformed_boundary", 0) == ref.skipped.get("malformed_boundary", 0) + 1
    assert src.counts["polygons"] == ref.counts["polygons"] - 1


def test_deep_nesting_is_a_source_error(capsys, tmp_path):
    depth = 100_000
    path = tmp_path / "deep.city.json"
    path.write_text('{"type": "CityJSON", "version": "2.0", "CityObjects": ' + "[" * depth + "]" * depth + "}")
    with pytest.raises(SourceError, match="deep.city.json: JSON nested too deeply"):
        load_cityjson(path)
    assert cli(["info", str(path)]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("citygeo: error: ") and "\n" not in err and "nested too deeply" in err


def test_degrees_declared_on_metres_are_refused(capsys, rotterdam, tmp_path):
    doc = copy.deepcopy(rotterdam)
    doc.setdefault("metadata", {})["referenceSystem"] = "https://www.opengis.net/def/crs/EPSG/0/4326"
    path = write_doc(tmp_path / "wgs.city.json", doc)
    with pytest.raises(CRSError, match="not longitudes and latitudes"):
        file_info(path)
    assert cli(["info", str(path)]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith(f"citygeo: error: {path}: declares EPSG:4326") and "\n" not in err


def test_numeric_semantic_surface_type(rotterdam, tmp_path):
    """The fuzzer's minimal case: ``"surfaces": [{"type": 5}], "values": [0]`` on a MultiSurface."""
    doc = copy.deepcopy(rotterdam)
    g = first_building(doc)["geometry"][0]
    g["semantics"] = {"surfaces": [{"type": 5}], "values": [0] * len(g["boundaries"])}
    city = load_cityjson(write_doc(tmp_path / "sem.city.json", doc))
    assert len(city.buildings) == len(load_cityjson(write_doc(tmp_path / "b.city.json", rotterdam)).buildings)


def test_non_finite_transform(rotterdam, tmp_path):
    doc = copy.deepcopy(rotterdam)
    doc["transform"] = {"scale": [1e308, 1e308, 1e308], "translate": [0, 0, 0]}  # every vertex overflows
    path = write_doc(tmp_path / "t.city.json", doc)
    with pytest.raises(CityGeoError, match="t.city.json: no buildings found.*absurd_coordinate"):
        file_info(path)
    doc["transform"] = {"scale": [1e300, 1e300, 1e300], "translate": [0, 0, 0]}  # finite, but absurd
    with pytest.raises(CityGeoError, match="t.city.json: no buildings found.*absurd_coordinate"):
        file_info(write_doc(path, doc))
