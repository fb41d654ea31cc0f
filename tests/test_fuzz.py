"""Property-based fuzzing of the readers (CityGML, CityJSON, OBJ, OSM), the study TOML loader, pose tables,
PNG query images and exported models.

The property: whatever the damage, a reader either returns a city whose coordinates and extent are finite,
or raises the project's own :class:`~citygeo.errors.CityGeoError` with a message that names the file. Any
other exception (a traceback for the user) fails the test, and Hypothesis shrinks it to a minimal file.
Cases come from :mod:`helpers.fuzzing` (mutations of small extracts of the real files); ``CITYGEO_FUZZ=long`` (``make
fuzz``) runs many more. Crashes the fuzzer found are kept below as regression tests (``test_found_*``).
"""

from __future__ import annotations

import shutil
import tempfile
from pathlib import Path

import numpy as np
import pytest
from helpers import fuzzing
from hypothesis import given, settings
from hypothesis import strategies as st

from citygeo.errors import CityGeoError
from citygeo.load import load_city

pytestmark = pytest.mark.filterwarnings("ignore::RuntimeWarning")


def _load_checked(path: Path, crs: str | None = None) -> None:
    """The property: a sound city or one CityGeoError naming ``path``."""
    try:
        city = load_city(path, crs=crs)
    except CityGeoError as exc:
        assert str(path) in str(exc), f"error does not name the file: {exc}"
        assert "\n" not in str(exc).strip() or str(path) in str(exc).splitlines()[0], str(exc)
        return
    if city.buildings:
        assert np.isfinite(city.extent()).all(), city.extent()
        assert np.isfinite(city.vertices[city.triangles]).all()
        assert np.abs(city.vertices[city.triangles]).max() <= 1e8


def _write(data: bytes | str, name: str, extra: Path | None = None) -> Path:
    folder = Path(tempfile.mkdtemp(prefix="citygeo-fuzz-"))
    path = folder / name
    path.write_bytes(data if isinstance(data, bytes) else data.encode())
    if extra is not None:
        shutil.copy(extra, folder / extra.name)
    return path


def _run(data: bytes | str, name: str, crs: str | None = None, extra: Path | None = None) -> None:
    path = _write(data, name, extra)
    try:
        _load_checked(path, crs)
    finally:
        shutil.rmtree(path.parent, ignore_errors=True)


def _json_bytes(doc: object) -> bytes:
    import json

    try:
        return json.dumps(doc).encode()
    except (RecursionError, ValueError):  # a mutation too deep for the encoder: send it as it would be typed
        return b"[" * 5000 + b"]" * 5000


# -- CityJSON -------------------------------------------------------------------------------------------------
@settings(max_examples=fuzzing.examples(120))
@given(doc=fuzzing.mutated_tree(fuzzing.cityjson_seed()))
def test_fuzz_cityjson_structure(doc):
    _run(_json_bytes(doc), "m.city.json", crs="EPSG:28992")


@settings(max_examples=fuzzing.examples(60))
@given(data=fuzzing.damaged_file(_json_bytes(fuzzing.cityjson_seed()), "gz"))
def test_fuzz_cityjson_bytes(data):
    payload, kind = data
    _run(payload, "m.city.json.gz" if kind == "gz" else "m.city.json", crs="EPSG:28992")


@settings(max_examples=fuzzing.examples(40))
@given(lines=st.lists(fuzzing.mutated_tree(fuzzing.cityjson_seed(1), max_ops=2), min_size=1, max_size=3))
def test_fuzz_cityjsonseq(lines):
    import json

    header = {k: v for k, v in fuzzing.cityjson_seed(1).items() if k not in ("CityObjects", "vertices")}
    header |= {"CityObjects": {}, "vertices": []}
    feats = []
    for doc in lines:
        objects = doc.get("CityObjects") if isinstance(doc, dict) else doc
        feats.append({"type": "CityJSONFeature", "id": next(iter(objects), "x") if isinstance(objects, dict) else "x",
                      "CityObjects": objects, "vertices": doc.get("vertices") if isinstance(doc, dict) else []})
    text = "\n".join(json.dumps(x) if len(json.dumps(x)) < 10**6 else "[" for x in [header, *feats])
    _run(text, "m.city.jsonl", crs="EPSG:28992")


# -- CityGML --------------------------------------------------------------------------------------------------
GML_ATTRS = ("srsName", "srsDimension", "{http://www.opengis.net/gml}id", "{http://www.w3.org/1999/xlink}href")


@settings(max_examples=fuzzing.examples(80))
@given(data=st.sampled_from(sorted(fuzzing.citygml_seeds())).flatmap(
    lambda name: fuzzing.mutated_xml(fuzzing.citygml_seeds()[name], GML_ATTRS)))
def test_fuzz_citygml_structure(data):
    _run(data, "m.gml")


@settings(max_examples=fuzzing.examples(60))
@given(data=st.sampled_from(sorted(fuzzing.citygml_seeds())).flatmap(
    lambda name: fuzzing.damaged_file(fuzzing.citygml_seeds()[name], "gz")))
def test_fuzz_citygml_bytes(data):
    payload, kind = data
    _run(payload, "m.gml.gz" if kind == "gz" else "m.gml")


# -- OBJ ------------------------------------------------------------------------------------------------------
MTL = fuzzing.DATA / "3dfier.mtl"


@settings(max_examples=fuzzing.examples(80))
@given(text=fuzzing.mutated_obj(fuzzing.obj_seed()))
def test_fuzz_obj_structure(text):
    _run(text, "m.obj", crs="EPSG:28992", extra=MTL)


@settings(max_examples=fuzzing.examples(40))
@given(data=fuzzing.damaged_file(fuzzing.obj_seed().encode(), "gz"))
def test_fuzz_obj_bytes(data):
    payload, kind = data
    _run(payload, "m.obj.gz" if kind == "gz" else "m.obj", crs="EPSG:28992", extra=MTL)


# -- OSM (read and extruded, as `citygeo aoi` does) -----------------------------------------------------------
OSM_ATTRS = ("lat", "lon", "ref", "k", "v", "id", "type", "role")


@settings(max_examples=fuzzing.examples(50))
@given(data=fuzzing.mutated_xml(fuzzing.osm_seed(), OSM_ATTRS))
def test_fuzz_osm_structure(data):
    _run(data, "m.osm")


@settings(max_examples=fuzzing.examples(25))
@given(data=fuzzing.damaged_file(fuzzing.osm_seed(), "bz2"))
def test_fuzz_osm_bytes(data):
    payload, kind = data
    _run(payload, "m.osm.bz2" if kind == "bz2" else "m.osm")


# -- the study TOML loader ------------------------------------------------------------------------------------
def _load_config_checked(text: str | bytes) -> None:
    from pipeline.study.runner import load_config

    path = _write(text, "study.toml")
    try:
        load_config(path)
    except CityGeoError as exc:
        assert str(path) in str(exc), f"error does not name the file: {exc}"
    finally:
        shutil.rmtree(path.parent, ignore_errors=True)


@settings(max_examples=fuzzing.examples(120))
@given(doc=st.sampled_from(sorted(fuzzing.toml_seeds())).flatmap(
    lambda name: fuzzing.mutated_tree(fuzzing.toml_seeds()[name], fuzzing.toml_values)))
def test_fuzz_study_config_structure(doc):
    _load_config_checked(fuzzing.toml_text(doc))


@settings(max_examples=fuzzing.examples(60))
@given(data=st.sampled_from(sorted(fuzzing.toml_seeds())).flatmap(
    lambda name: fuzzing.mutated_bytes(fuzzing.toml_text(fuzzing.toml_seeds()[name]).encode())))
def test_fuzz_study_config_bytes(data):
    _load_config_checked(data)


# -- pose tables (render --poses): in range for the AOI, or one error naming the file --------------------------
@pytest.fixture(scope="module")
def pose_bundle(tmp_path_factory):
    from helpers.bundles import make_bundle, poses_frame, wall_mesh

    from citygeo.bundle import read_bundle

    return read_bundle(make_bundle(tmp_path_factory.mktemp("fuzz_bundle") / "b", wall_mesh(),
                                   poses_frame([{"x": 1.0, "y": 1.0, "yaw_deg": 0.0, "pitch_deg": 0.0}]),
                                   origin=(1000.0, 2000.0), size=(50.0, 40.0)))


@settings(max_examples=fuzzing.examples(80))
@given(cols=fuzzing.pose_table((1000.0, 2000.0), (50.0, 40.0)), skip=st.booleans())
def test_fuzz_pose_table(pose_bundle, cols, skip):
    import pandas as pd

    from citygeo.queries import out_of_range, read_pose_table

    folder = Path(tempfile.mkdtemp(prefix="citygeo-fuzz-"))
    path = folder / "poses.parquet"
    try:
        try:
            pd.DataFrame(cols).to_parquet(path)
        except Exception:  # noqa: BLE001 - pyarrow cannot store this mix of types: not a table anyone can give
            return
        try:
            table = read_pose_table(path, pose_bundle, skip_invalid=skip)
        except CityGeoError as exc:
            assert str(path) in str(exc), exc
            return
        assert len(table) > 0
        for c in fuzzing.POSE_COLUMNS:
            assert np.isfinite(table[c].to_numpy(np.float64)).all(), c
        assert not any(m.any() for m in out_of_range(table, pose_bundle).values())
    finally:
        shutil.rmtree(folder, ignore_errors=True)


# -- PNG query images: decoded within the limits, or one error naming the file ---------------------------------
def _png_checked(data: bytes) -> None:
    from citygeo.images import MAX_PIXELS, read_image

    path = _write(data, "q.png")
    try:
        pic = read_image(path, f"--edges {path}")
        assert pic.pixels.shape[0] * pic.pixels.shape[1] <= MAX_PIXELS
    except CityGeoError as exc:
        assert str(path) in str(exc), exc
    finally:
        shutil.rmtree(path.parent, ignore_errors=True)


@settings(max_examples=fuzzing.examples(60))
@given(data=fuzzing.mutated_bytes(fuzzing.png_seed()))
def test_fuzz_png_bytes(data):
    _png_checked(data)


@settings(max_examples=fuzzing.examples(60))
@given(data=fuzzing.crafted_png())
def test_fuzz_png_crafted(data):
    _png_checked(data)


# -- exported models: a network, or one error naming the folder ------------------------------------------------
def _export_checked(change) -> None:
    from learn.export import load_exported

    folder = Path(tempfile.mkdtemp(prefix="citygeo-fuzz-")) / "export"
    shutil.copytree(fuzzing.export_seed(), folder)
    try:
        change(folder)
        try:
            model, cfg = load_exported(folder)
        except CityGeoError as exc:
            assert str(folder) in str(exc), exc
            return
        assert not model.training and cfg["in_channels"] == len(cfg["channels"])
    finally:
        shutil.rmtree(folder.parent, ignore_errors=True)


def _export_config():
    import json

    return json.loads((fuzzing.export_seed() / "config.json").read_text())


@settings(max_examples=fuzzing.examples(60))
@given(doc=st.builds(lambda: None).flatmap(lambda _: fuzzing.mutated_tree(_export_config())))
def test_fuzz_export_config(doc):
    _export_checked(lambda f: (f / "config.json").write_bytes(_json_bytes(doc)))


@settings(max_examples=fuzzing.examples(60))
@given(data=st.builds(lambda: None).flatmap(
    lambda _: fuzzing.mutated_bytes((fuzzing.export_seed() / "model.safetensors").read_bytes()[:4096])),
    fix_sha=st.booleans())
def test_fuzz_export_weights(data, fix_sha):
    import hashlib
    import json

    def change(folder):
        tail = (folder / "model.safetensors").read_bytes()[4096:]
        (folder / "model.safetensors").write_bytes(data + tail)
        if fix_sha:  # a crafted file with a matching config: the header checks are what stands
            cfg = json.loads((folder / "config.json").read_text())
            cfg["sha256"] = hashlib.sha256(data + tail).hexdigest()
            (folder / "config.json").write_text(json.dumps(cfg))

    _export_checked(change)


def test_seeds_are_real_and_load():
    """The unmutated seeds load into buildings (so the fuzz cases start from working files)."""
    import json

    for data, name, crs in ((json.dumps(fuzzing.cityjson_seed()), "s.city.json", "EPSG:28992"),
                            (fuzzing.obj_seed(), "s.obj", "EPSG:28992"), (fuzzing.osm_seed(), "s.osm", None),
                            *((v, f"{k}.gml", None) for k, v in fuzzing.citygml_seeds().items())):
        path = _write(data, name, MTL if name.endswith(".obj") else None)
        try:
            assert load_city(path, crs=crs).buildings, name
        finally:
            shutil.rmtree(path.parent, ignore_errors=True)
    from pipeline.study.runner import load_config

    for name, doc in fuzzing.toml_seeds().items():
        path = _write(fuzzing.toml_text(doc), f"{name}.toml")
        try:
            assert load_config(path).aois, name
        finally:
            shutil.rmtree(path.parent, ignore_errors=True)
    from citygeo.images import read_image
    from learn.export import load_exported

    png = _write(fuzzing.png_seed(), "seed.png")
    try:
        assert read_image(png).pixels.shape == (30, 40)
    finally:
        shutil.rmtree(png.parent, ignore_errors=True)
    assert load_exported(fuzzing.export_seed())[1]["channels"] == ["edges", "faces"]


# -- crashes the fuzzer found, kept as regression tests -------------------------------------------------------
OSM_NODE = ('<node id="{id}" version="1" lat="{lat}" lon="{lon}"/>')


def _osm(nodes: str, way: str = "") -> str:
    return f'<?xml version="1.0" encoding="UTF-8"?>\n<osm version="0.6">{nodes}{way}</osm>\n'


def test_found_osm_fractional_node_id():
    """osmium raised ``ValueError: illegal id: '3.5'`` (a traceback), now a SourceError naming the file."""
    text = _osm(OSM_NODE.format(id="3.5", lat="52.5", lon="13.4"))
    path = _write(text, "m.osm")
    try:
        with pytest.raises(CityGeoError, match=f"{path}: cannot read OSM data: .*illegal id"):
            load_city(path)
    finally:
        shutil.rmtree(path.parent, ignore_errors=True)


def test_found_cityjson_numeric_surface_type():
    """The issue's fuzzer find: ``"surfaces": [{"type": 5}]`` was an AttributeError at city.py:42."""
    doc = fuzzing.cityjson_seed(1)
    import copy
    import json

    doc = copy.deepcopy(doc)
    g = next(iter(doc["CityObjects"].values()))["geometry"][0]
    g["semantics"] = {"surfaces": [{"type": 5}], "values": [0]}
    _run(json.dumps(doc), "m.city.json", crs="EPSG:28992")


def test_found_osm_unparsable_coordinate():
    """osmium raised ``InvalidLocationError: wrong format for coordinate: '1e+300'`` (not a RuntimeError)."""
    path = _write(_osm(OSM_NODE.format(id="1", lat="1e+300", lon="13.4")), "m.osm")
    try:
        with pytest.raises(CityGeoError, match=f"{path}: cannot read OSM data: .*coordinate"):
            load_city(path)
    finally:
        shutil.rmtree(path.parent, ignore_errors=True)


def test_found_cityjson_geometry_type_list():
    """``"type": [...]`` on a geometry was ``TypeError: unhashable type: 'list'`` (a set lookup)."""
    import copy
    import json

    doc = copy.deepcopy(fuzzing.cityjson_seed(1))
    next(iter(doc["CityObjects"].values()))["geometry"][0]["type"] = ["MultiSurface"]
    path = _write(json.dumps(doc), "m.city.json")
    try:
        with pytest.raises(CityGeoError, match=f"{path}: no buildings found.*malformed_geometry"):
            from citygeo.info import file_info

            file_info(path, crs="EPSG:28992")
    finally:
        shutil.rmtree(path.parent, ignore_errors=True)


def test_found_export_weights_named_with_a_nul_byte():
    """``"weights": "\\x00"`` made ``Path.resolve`` raise ValueError (embedded null byte)."""
    import json

    def change(folder):
        cfg = json.loads((folder / "config.json").read_text())
        cfg["weights"] = "\x00"
        (folder / "config.json").write_text(json.dumps(cfg))

    _export_checked(change)
