"""CityJSON 1.x / 2.0 and CityJSONSeq loader: the real Rotterdam file, variants made from it, inline cases."""

from __future__ import annotations

import copy
import gzip
import json
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial import cKDTree

from citygeo.city import SurfaceClass
from citygeo.crs import crs_label
from citygeo.errors import SourceError
from citygeo.sources.cityjson import load_cityjson

ROTTERDAM = "rotterdam_subset_lod2.city.json.gz"


@pytest.fixture(scope="module")
def rotterdam_doc(data_dir: Path) -> dict:
    with gzip.open(data_dir / ROTTERDAM, "rt", encoding="utf-8") as f:
        return json.load(f)


@pytest.fixture(scope="module")
def rotterdam(data_dir: Path):
    return load_cityjson(data_dir / ROTTERDAM)


# -- helpers ------------------------------------------------------------------------------------------
def _real_vertices(doc: dict) -> np.ndarray:
    v = np.asarray(doc["vertices"], np.float64)
    tf = doc.get("transform")
    return v * tf["scale"] + tf["translate"] if tf else v


def _map_boundaries(b, fn):
    return [_map_boundaries(x, fn) for x in b] if isinstance(b, list) else fn(b)


def _indices(b) -> list[int]:
    return [i for x in b for i in _indices(x)] if isinstance(b, list) else [b]


def to_seq(doc: dict) -> str:
    """CityJSONSeq text: the header, then one CityJSONFeature per root Building with its local vertices."""
    header = {k: v for k, v in doc.items() if k not in ("CityObjects", "vertices", "appearance")}
    header.update({"CityObjects": {}, "vertices": []})
    lines = [json.dumps(header)]
    objs = doc["CityObjects"]
    for rid, root in objs.items():
        if root.get("parents"):
            continue
        members = [rid]
        for m in members:
            members.extend(objs[m].get("children", []))
        geoms = [g for m in members for g in objs[m].get("geometry", [])]
        used = sorted({i for g in geoms for i in _indices(g["boundaries"])})
        remap = {old: new for new, old in enumerate(used)}
        fobjs = {}
        for m in members:
            o = copy.deepcopy(objs[m])
            for g in o.get("geometry", []):
                g["boundaries"] = _map_boundaries(g["boundaries"], remap.__getitem__)
                g.pop("texture", None)
            fobjs[m] = o
        lines.append(json.dumps({"type": "CityJSONFeature", "id": rid, "CityObjects": fobjs,
                                 "vertices": [doc["vertices"][i] for i in used]}))
    return "\n".join(lines) + "\n"


def to_v11(doc: dict) -> dict:
    """The same city as CityJSON 1.1, quantised again with another transform."""
    out = copy.deepcopy(doc)
    out.pop("appearance", None)
    for o in out["CityObjects"].values():
        for g in o.get("geometry", []):
            g.pop("texture", None)
    real = _real_vertices(doc)
    scale, translate = np.array([0.0005, 0.0005, 0.0005]), np.array([90000.0, 435000.0, -5.0])
    out["version"] = "1.1"
    out["transform"] = {"scale": scale.tolist(), "translate": translate.tolist()}
    out["vertices"] = np.round((real - translate) / scale).astype(np.int64).tolist()
    return out


def to_v10(doc: dict) -> dict:
    """CityJSON 1.0 style: no transform (real-valued vertices), numeric lod, a URN referenceSystem."""
    out = to_v11(doc)
    out["version"] = "1.0"
    out["vertices"] = _real_vertices(doc).tolist()
    del out["transform"]
    out["metadata"] = {"referenceSystem": "urn:ogc:def:crs:EPSG::7415"}
    for o in out["CityObjects"].values():
        for g in o.get("geometry", []):
            g["lod"] = int(float(g["lod"]))
    return out


def assert_same_geometry(a, b) -> None:
    assert [x.source_id for x in a.buildings] == [x.source_id for x in b.buildings]
    assert len(a.triangles) == len(b.triangles)
    assert a.n_facets == b.n_facets
    assert np.array_equal(np.bincount(a.facet_class, minlength=4), np.bincount(b.facet_class, minlength=4))
    assert len(a.vertices) == len(b.vertices)
    for p, q in ((a.vertices, b.vertices), (b.vertices, a.vertices)):
        d, _ = cKDTree(q).query(p)
        assert d.max() < 1e-3


def write(path: Path, doc: dict | str) -> Path:
    path.write_text(doc if isinstance(doc, str) else json.dumps(doc))
    return path


def cube_solid(x0: float, n: int = 0, size: float = 10.0) -> tuple[list[list[float]], list]:
    """Vertices and Solid boundaries (ground, roof, 4 walls, outward) of an axis-aligned cube at x0."""
    s = size
    v = [[x0, 0, 0], [x0 + s, 0, 0], [x0 + s, s, 0], [x0, s, 0],
         [x0, 0, s], [x0 + s, 0, s], [x0 + s, s, s], [x0, s, s]]
    faces = [[0, 3, 2, 1], [4, 5, 6, 7], [0, 1, 5, 4], [1, 2, 6, 5], [2, 3, 7, 6], [3, 0, 4, 7]]
    return v, [[[[i + n for i in f]] for f in faces]]


CUBE_SEMANTICS = {"surfaces": [{"type": "GroundSurface"}, {"type": "RoofSurface"}, {"type": "WallSurface"}],
                  "values": [[0, 1, 2, 2, 2, 2]]}


def small_doc(objects: dict, vertices: list, **extra) -> dict:
    return {"type": "CityJSON", "version": "2.0", "CityObjects": objects, "vertices": vertices, **extra}


# -- the real file ------------------------------------------------------------------------------------
def test_rotterdam_buildings_and_semantics(rotterdam):
    c = rotterdam
    info = c.sources[0]
    assert info.format == "cityjson" and info.version == "2.0"
    assert len(c.buildings) == 16
    assert info.counts["lod_2"] == 16
    classes = np.bincount(c.facet_class, minlength=4)
    assert classes[SurfaceClass.WALL] > 0 and classes[SurfaceClass.ROOF] > 0
    assert classes[SurfaceClass.GROUND] == 16  # one flat ground surface per building
    assert classes[SurfaceClass.OTHER] == 0
    # The 12 zero-area walls of the file ([a, a, b, b] rings) are all it drops.
    assert info.skipped == {"degenerate_polygon": 12}
    assert c.n_facets < info.counts["polygons"]
    assert all(b.height > 2 for b in c.buildings)


def test_rotterdam_crs_and_extent(data_dir, rotterdam):
    assert rotterdam.crs is None  # the file declares none
    minx, miny, maxx, maxy = rotterdam.extent()
    assert 90_000 < minx < maxx < 91_100 and 435_500 < miny < maxy < 436_100  # Delfshaven in RD New
    c = load_cityjson(data_dir / ROTTERDAM, crs="EPSG:7415")  # RD New + NAP: the horizontal part is kept
    assert crs_label(c.crs) == "EPSG:28992"
    assert c.sources[0].crs_name == "EPSG:28992"


def test_seq_and_v11_load_to_the_same_geometry(tmp_path, rotterdam_doc, rotterdam):
    seq = write(tmp_path / "rotterdam.city.jsonl", to_seq(rotterdam_doc))
    c_seq = load_cityjson(seq)
    assert c_seq.sources[0].counts["features"] == 16
    assert_same_geometry(rotterdam, c_seq)
    c11 = load_cityjson(write(tmp_path / "rotterdam_v11.city.json", to_v11(rotterdam_doc)))
    assert c11.sources[0].version == "1.1"
    assert_same_geometry(rotterdam, c11)
    c10 = load_cityjson(write(tmp_path / "rotterdam_v10.city.json", to_v10(rotterdam_doc)))
    assert_same_geometry(rotterdam, c10)
    assert crs_label(c10.crs) == "EPSG:28992"


def test_gzipped_seq(tmp_path, rotterdam_doc, rotterdam):
    p = tmp_path / "rotterdam.city.jsonl.gz"
    p.write_bytes(gzip.compress(to_seq(rotterdam_doc).encode()))
    assert_same_geometry(rotterdam, load_cityjson(p))


def test_declared_reference_system_and_override(tmp_path):
    v, bnd = cube_solid(0.0)
    objs = {"B": {"type": "Building", "geometry": [{"type": "Solid", "lod": "1", "boundaries": bnd}]}}
    doc = small_doc(objs, v, metadata={"referenceSystem": "https://www.opengis.net/def/crs/EPSG/0/7415"})
    c = load_cityjson(write(tmp_path / "a.city.json", doc))
    assert crs_label(c.crs) == "EPSG:28992"
    assert c.sources[0].crs_name == "https://www.opengis.net/def/crs/EPSG/0/7415"
    assert crs_label(load_cityjson(tmp_path / "a.city.json", crs="EPSG:25833").crs) == "EPSG:25833"


# -- inline cases -------------------------------------------------------------------------------------
def test_solid_building_with_building_part(tmp_path):
    v1, b1 = cube_solid(0.0)
    v2, b2 = cube_solid(20.0, n=8, size=5.0)
    # integer vertices with a transform (1 cm)
    verts = (np.asarray(v1 + v2) * 100).astype(int).tolist()
    objs = {
        "B1": {"type": "Building", "children": ["P1"], "attributes": {"measuredHeight": 12.5},
               "geometry": [{"type": "Solid", "lod": "2", "boundaries": b1, "semantics": CUBE_SEMANTICS}]},
        "P1": {"type": "BuildingPart", "parents": ["B1"],
               "geometry": [{"type": "Solid", "lod": "2", "boundaries": b2, "semantics": CUBE_SEMANTICS}]},
        "road": {"type": "Road", "geometry": []},
    }
    doc = small_doc(objs, verts, transform={"scale": [0.01, 0.01, 0.01], "translate": [1000.0, 2000.0, 0.0]})
    c = load_cityjson(write(tmp_path / "b.city.json", doc))
    assert len(c.buildings) == 1
    b = c.buildings[0]
    assert b.source_id == "B1" and b.parts == 1 and b.height == 12.5 and b.ground_z == 0.0
    assert c.n_facets == 12 and len(c.triangles) == 24
    classes = np.bincount(c.facet_class, minlength=4)
    assert classes[SurfaceClass.WALL] == 8
    assert classes[SurfaceClass.ROOF] == 2 and classes[SurfaceClass.GROUND] == 2
    assert c.sources[0].skipped == {"non_building_object": 1}
    assert c.sources[0].counts["building_parts"] == 1
    assert np.isclose(b.footprint.area, 100 + 25)
    assert c.vertices[:, 0].min() == pytest.approx(1000.0)


def test_nested_and_orphan_parts(tmp_path):
    v1, b1 = cube_solid(0.0)
    v2, b2 = cube_solid(20.0, n=8)
    v3, b3 = cube_solid(40.0, n=16)
    objs = {
        # a part listed before its parent, and a part of a part: both go to B
        "P2": {"type": "BuildingPart", "parents": ["P1"],
               "geometry": [{"type": "Solid", "lod": 2, "boundaries": b2}]},
        "P1": {"type": "BuildingPart", "parents": ["B"], "children": ["P2"],
               "geometry": [{"type": "Solid", "lod": 2, "boundaries": b1}]},
        "B": {"type": "Building", "children": ["P1"]},
        "orphan": {"type": "BuildingPart", "parents": ["nobody"],
                   "geometry": [{"type": "Solid", "lod": 2, "boundaries": b3}]},
    }
    c = load_cityjson(write(tmp_path / "n.city.json", small_doc(objs, v1 + v2 + v3)))
    assert [b.source_id for b in c.buildings] == ["B", "orphan"]
    assert c.buildings[0].parts == 2
    assert c.sources[0].counts["orphan_building_parts"] == 1
    assert np.bincount(c.facet_building).tolist() == [12, 6]


def test_lod_choice(tmp_path):
    v, solid = cube_solid(0.0)
    # LoD2: the box with its roof split in two coplanar halves (MultiSurface): 7 polygons, still 6 facets
    v2 = v + [[5, 0, 10], [5, 10, 10]]
    ms = [s for s in solid[0] if s != [[4, 5, 6, 7]]] + [[[4, 8, 9, 7]], [[8, 5, 6, 9]]]
    objs = {"B": {"type": "Building", "geometry": [
        {"type": "Solid", "lod": "1", "boundaries": solid},
        {"type": "MultiSurface", "lod": "2.2", "boundaries": ms},
        {"type": "GeometryInstance", "template": 0, "boundaries": [0], "transformationMatrix": [0] * 16},
    ]}}
    p = write(tmp_path / "l.city.json", small_doc(objs, v2))
    c = load_cityjson(p)
    assert c.sources[0].counts["lod_2.2"] == 1 and c.sources[0].counts["polygons"] == 7
    assert c.n_facets == 6 and c.sources[0].skipped == {"geometry_instance": 1}
    c1 = load_cityjson(p, lod="1.3")
    assert c1.sources[0].counts["lod_1"] == 1 and c1.sources[0].counts["polygons"] == 6
    c0 = load_cityjson(p, lod="LoD0")
    assert len(c0.buildings) == 0
    assert c0.sources[0].skipped["no_geometry_at_or_below_lod"] == 1


def test_building_lod0_with_higher_lod_parts(tmp_path):
    """3D BAG layout: LoD 0 footprint on the Building, LoD 1.2 / 2.2 solids on its BuildingPart."""
    v, solid = cube_solid(0.0)
    footprint = [[[0, 3, 2, 1]]]
    objs = {
        "B": {"type": "Building", "children": ["B-0"],
              "geometry": [{"type": "MultiSurface", "lod": "0", "boundaries": footprint}]},
        "B-0": {"type": "BuildingPart", "parents": ["B"], "geometry": [
            {"type": "Solid", "lod": "1.2", "boundaries": solid},
            {"type": "Solid", "lod": "2.2", "boundaries": solid, "semantics": CUBE_SEMANTICS}]},
    }
    p = write(tmp_path / "bag.city.json", small_doc(objs, v))
    c = load_cityjson(p)
    info = c.sources[0]
    assert info.skipped == {"building_geometry_below_parts_lod": 1}
    assert info.counts["lod_2.2"] == 1 and "lod_0" not in info.counts
    assert c.n_facets == 6 and c.buildings[0].parts == 1
    assert np.bincount(c.facet_class, minlength=4)[SurfaceClass.OTHER] == 0
    c0 = load_cityjson(p, lod=0)
    assert c0.sources[0].counts["lod_0"] == 1 and c0.n_facets == 1
    assert c0.sources[0].skipped == {"no_geometry_at_or_below_lod": 1}


def test_multisolid_interior_shell_and_duplicate_lod(tmp_path):
    v1, b1 = cube_solid(0.0)
    v2, b2 = cube_solid(20.0, n=8)
    vin, bin_ = cube_solid(2.0, n=16, size=2.0)
    objs = {"B": {"type": "Building", "geometry": [
        {"type": "CompositeSolid", "lod": "2", "boundaries": [b1 + bin_, b2],
         "semantics": {"surfaces": CUBE_SEMANTICS["surfaces"], "values": [CUBE_SEMANTICS["values"], None]}},
        # the same first cube again at the same LoD: its polygons are counted once
        {"type": "Solid", "lod": "2", "boundaries": b1},
    ]}}
    c = load_cityjson(write(tmp_path / "m.city.json", small_doc(objs, v1 + v2 + vin)))
    info = c.sources[0]
    assert info.skipped == {"solid_interior_shell": 1}
    assert info.counts["polygons"] == 12 and c.n_facets == 12
    classes = np.bincount(c.facet_class, minlength=4)
    assert classes[SurfaceClass.OTHER] == 6 and classes[SurfaceClass.ROOF] == 1


# -- bad input ----------------------------------------------------------------------------------------
def test_bad_vertex_index_is_skipped_and_counted(tmp_path):
    v, bnd = cube_solid(0.0)
    bnd[0][2] = [[0, 1, 999, 4]]
    objs = {"B": {"type": "Building", "geometry": [{"type": "Solid", "lod": "2", "boundaries": bnd}]}}
    c = load_cityjson(write(tmp_path / "v.city.json", small_doc(objs, v)))
    assert c.sources[0].skipped == {"bad_vertex_index": 1}
    assert c.n_facets == 5 and len(c.buildings) == 1


def test_integer_vertices_without_transform(tmp_path):
    v, bnd = cube_solid(0.0)
    objs = {"B": {"type": "Building", "geometry": [{"type": "Solid", "lod": "2", "boundaries": bnd}]}}
    c = load_cityjson(write(tmp_path / "t.city.json", small_doc(objs, [[int(x) for x in p] for p in v])))
    assert c.n_facets == 6 and c.buildings[0].height == 10.0


def test_malformed_and_truncated_json(tmp_path, data_dir):
    text = gzip.decompress((data_dir / ROTTERDAM).read_bytes()).decode()
    p = write(tmp_path / "cut.city.json", text[: len(text) // 2])
    with pytest.raises(SourceError, match=r"malformed JSON at line \d+ column \d+: .*truncated"):
        load_cityjson(p)
    p = write(tmp_path / "bad.city.json", '{"type": "CityJSON",\n "version": "2.0", oops}')
    with pytest.raises(SourceError, match="malformed JSON at line 2 column 20: Expecting property name"):
        load_cityjson(p)
    with pytest.raises(SourceError, match="empty file"):
        load_cityjson(write(tmp_path / "empty.city.json", ""))
    gz = tmp_path / "cut.city.json.gz"
    gz.write_bytes((data_dir / ROTTERDAM).read_bytes()[:3000])
    with pytest.raises(SourceError, match="gzip"):
        load_cityjson(gz)
    with pytest.raises(SourceError, match="cannot read"):
        load_cityjson(tmp_path / "missing.city.json")


def test_not_cityjson(tmp_path):
    with pytest.raises(SourceError, match="not a CityJSON file"):
        load_cityjson(write(tmp_path / "fc.json", {"type": "FeatureCollection", "features": []}))
    with pytest.raises(SourceError, match="not a CityJSON file"):
        load_cityjson(write(tmp_path / "list.json", "[1, 2, 3]\n"))


def test_truncated_seq_names_the_line(tmp_path, rotterdam_doc):
    lines = to_seq(rotterdam_doc).splitlines()
    lines[-1] = lines[-1][:50]
    with pytest.raises(SourceError, match=f"malformed JSON at line {len(lines)} column"):
        load_cityjson(write(tmp_path / "cut.city.jsonl", "\n".join(lines)))
    # a line that is valid JSON but not a feature is skipped and counted
    lines[-1] = json.dumps({"type": "Something"})
    c = load_cityjson(write(tmp_path / "odd.city.jsonl", "\n".join(lines)))
    assert len(c.buildings) == 15 and c.sources[0].skipped["not_a_cityjson_feature"] == 1
