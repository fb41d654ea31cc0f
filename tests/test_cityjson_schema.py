"""The CityJSON that citygeo writes, checked against the official CityJSON 2.0 schemas (tests/data, CC0) and
for closed, consistently and outward oriented shells."""

from __future__ import annotations

import copy
import json
from collections import Counter

import jsonschema
import numpy as np
import pytest
from referencing import Registry, Resource

from citygeo.cityjson_write import cityjson_dict
from citygeo.load import load_city
from pipeline.cli import main as cli

SCHEMA_VERSION = "2.0.2"


@pytest.fixture(scope="module")
def validator(data_dir):
    folder = data_dir / f"cityjson_schemas_{SCHEMA_VERSION}"
    schemas = [json.loads(p.read_text()) for p in sorted(folder.glob("*.schema.json"))]
    registry = Registry().with_resources((s["$id"], Resource.from_contents(s)) for s in schemas)
    root = next(s for s in schemas if s["$id"].endswith("/cityjson.schema.json"))
    assert root["title"] == f"CityJSON v{SCHEMA_VERSION}"
    jsonschema.Draft7Validator.check_schema(root)
    return jsonschema.Draft7Validator(root, registry=registry)


@pytest.fixture(scope="module")
def extruded(data_dir, tmp_path_factory):
    """`citygeo extrude` of the real Mitte OSM extract, as a user runs it."""
    out = tmp_path_factory.mktemp("cj") / "mitte.city.json"
    assert cli(["extrude", str(data_dir / "berlin_mitte_leipziger.osm.pbf"), "-o", str(out),
                "--crs", "EPSG:25833"]) == 0
    return json.loads(out.read_text())


def schema_errors(validator, doc):
    return [f"{'/'.join(map(str, e.absolute_path))}: {e.message}" for e in validator.iter_errors(doc)]


def sample(doc, every=10):
    """The document with every ``every``-th top-level object (and its children), all vertices: jsonschema
    takes about 0.1 s per object, so the 410 Mitte buildings are validated in a spread of about 40."""
    objs = doc["CityObjects"]
    top = [k for k, o in objs.items() if not o.get("parents")][::every]
    keep = {k: objs[k] for k in top}
    for k in top:
        keep.update({c: objs[c] for c in objs[k].get("children", [])})
    return {**doc, "CityObjects": keep}


def test_extruded_cityjson_is_valid_cityjson_2(validator, extruded):
    assert extruded["type"] == "CityJSON" and extruded["version"] == "2.0"
    part = sample(extruded)
    assert len(part["CityObjects"]) >= 40
    with_parts = [k for k, o in extruded["CityObjects"].items() if "parts" in o.get("attributes", {})]
    part["CityObjects"].update({k: extruded["CityObjects"][k] for k in with_parts[:5]})  # merged OSM parts too
    assert with_parts
    assert schema_errors(validator, part) == []


def test_a_broken_document_fails_the_schema(validator, extruded):
    """The validator is live: documents that break the 2.0 rules are caught."""
    small = sample(extruded, every=200)
    assert schema_errors(validator, small) == []
    bad = copy.deepcopy(small)
    bad["version"] = "1.1"
    assert schema_errors(validator, bad)
    bad = copy.deepcopy(small)
    first = next(iter(bad["CityObjects"].values()))
    first["geometry"][0]["type"] = "Sphere"
    assert schema_errors(validator, bad)
    bad = copy.deepcopy(small)
    del bad["transform"]
    assert schema_errors(validator, bad)


@pytest.mark.parametrize("source", ["rotterdam_subset_lod2.city.json.gz", "berlin_lod2_3900_5819.gml.gz"])
def test_lod2_city_written_back_is_valid(validator, data_dir, source):
    """A real LoD2 model read and written again (CityJSON and CityGML sources)."""
    crs = "EPSG:7415" if "rotterdam" in source else None
    doc = cityjson_dict(load_city(data_dir / source, crs=crs), lod="2")
    assert schema_errors(validator, doc) == []
    types = Counter(g["type"] for o in doc["CityObjects"].values() for g in o.get("geometry", []))
    assert types  # at least one geometry written


def shells(doc):
    """(object id, shell) of every Solid and MultiSolid: a shell is a list of surfaces, each a list of rings."""
    for oid, obj in doc["CityObjects"].items():
        for g in obj.get("geometry", []):
            if g["type"] == "Solid":
                for shell in g["boundaries"]:
                    yield oid, shell
            elif g["type"] == "MultiSolid":
                for solid in g["boundaries"]:
                    for shell in solid:
                        yield oid, shell


def signed_volume(shell, v):
    """Volume enclosed by the shell (positive when its surfaces face outwards), from the rings' area vectors."""
    vol = 0.0
    for surface in shell:
        for ring in surface:
            p = v[ring]
            q = np.roll(p, -1, axis=0)
            area2 = np.cross(p, q).sum(axis=0)  # twice the ring's vector area (holes run the other way)
            vol += float(area2 @ p[0]) / 6.0
    return vol


def test_solid_shells_are_closed_and_consistently_outward(extruded):
    v = np.asarray(extruded["vertices"], np.float64) * np.asarray(extruded["transform"]["scale"])
    n_shells = 0
    for oid, shell in shells(extruded):
        n_shells += 1
        edges = Counter()
        for surface in shell:
            for ring in surface:
                assert len(ring) >= 3 and len(set(ring)) == len(ring), oid
                edges.update(zip(ring, ring[1:] + ring[:1], strict=True))
        # closed and consistently oriented: every directed edge once, its reverse once
        assert all(n == 1 for n in edges.values()), oid
        assert all(edges[(b, a)] == 1 for a, b in edges), oid
        assert signed_volume(shell, v) > 0, oid  # outward
    assert n_shells > 100


def test_shell_checks_catch_a_flipped_surface(extruded):
    oid, shell = next(shells(extruded))
    flipped = [surface if i else [ring[::-1] for ring in surface] for i, surface in enumerate(shell)]
    edges = Counter(e for s in flipped for ring in s for e in zip(ring, ring[1:] + ring[:1], strict=True))
    assert not all(edges[(b, a)] == 1 for a, b in edges)
    v = np.asarray(extruded["vertices"], np.float64)
    assert signed_volume([[r[::-1] for r in s] for s in shell], v) < 0
