"""An index is a checked whole (issue 30): its parts tied together in index.json, damaged or mismatched parts
refused in one line naming the part and the index, index.json checked field by field, impossible areas refused
before any work, interrupted builds resumable, one build at a time. Each case here fails on the code before it."""

from __future__ import annotations

import hashlib
import json
import os
import shutil
from pathlib import Path

import numpy as np
import pytest
from conftest import TINY_INDEX_BBOX, TINY_INDEX_FLAGS
from helpers.cli import fails
from PIL import Image

from citygeo.errors import CityGeoError
from citygeo.index_meta import read_index
from citygeo.index_parts import REQUIRED_PARTS, check_parts, describe_part, part
from citygeo.index_schema import index_problems
from pipeline.cli import main as cli

SAMPLE = "citygeo/samples/berlin_lod2_3910_5817.gml.gz"
pytestmark = pytest.mark.timeout(900)  # the session's tiny index is built by the first test (minutes when loaded)


def copy_index(index: Path, dest: Path) -> Path:
    """A copy of the index without the renders nothing reads after the build (views, calibration images)."""
    def skip(d: str, names: list[str]) -> list[str]:
        return [n for n in names if (Path(d) == index and n == "views")
                or (Path(d).name == "calibration" and n in ("clean", "corrupt"))]

    shutil.copytree(index, dest, ignore=skip)
    return dest


def edit_meta(index: Path, change) -> None:
    meta = json.loads((index / "index.json").read_text())
    change(meta)
    (index / "index.json").write_text(json.dumps(meta))


@pytest.fixture(scope="module")
def pngs(tmp_path_factory) -> dict[str, Path]:
    """Query images at the index camera's 40x30 (and a 1x1 pair)."""
    d = tmp_path_factory.mktemp("pngs")
    e = np.zeros((30, 40), np.uint8)
    e[10, 5:35] = 255
    f = np.zeros((30, 40), np.uint8)
    f[12:, 8:30] = 255
    Image.fromarray(e).save(d / "e.png")
    Image.fromarray(f).save(d / "f.png")
    Image.fromarray(np.zeros((1, 1), np.uint8)).save(d / "e1.png")
    Image.fromarray(np.zeros((1, 1), np.uint8)).save(d / "f1.png")
    return {"e": d / "e.png", "f": d / "f.png", "e1": d / "e1.png", "f1": d / "f1.png"}


def locate_fails(capsys, index: Path, pngs, *needles: str) -> str:
    return fails(capsys, ["locate", index, "--edges", pngs["e"], "--faces", pngs["f"], "-q"], str(index), *needles)


# -- 1. the parts, recorded --------------------------------------------------------------------------------------
def test_index_json_records_every_part(tiny_index):
    meta = json.loads((tiny_index / "index.json").read_text())
    assert meta["version"] == 2
    paths = [p["path"] for p in meta["parts"]]
    assert set(REQUIRED_PARTS) <= set(paths) and paths == sorted(paths)
    for p in meta["parts"]:
        assert p["index"] == meta["id"] and p["kind"] in ("file", "folder") and p["bytes"] > 0
    desc = part(meta, "database/descriptors.npy")
    assert desc["shape"] == [meta["counts"]["descriptors"], meta["descriptor"]["dim"]]
    assert desc["dtype"] == meta["database"]["dtype"] == "float16"  # stored as float16 since views are dropped
    assert desc["finite"] is True
    assert desc["sha256"] == hashlib.sha256((tiny_index / "database/descriptors.npy").read_bytes()).hexdigest()
    assert part(meta, "database/views.parquet")["rows"] == meta["counts"]["descriptors"]
    tiles = part(meta, "tiles")
    assert tiles["kind"] == "folder" and tiles["files"] > 2
    assert check_parts(tiny_index, meta, full=True) == []


def test_a_new_part_needs_no_code(tmp_path):
    """A stage adds a part (a skyline table, say): describe_part records it, the checks follow."""
    (tmp_path / "skylines").mkdir()
    np.save(tmp_path / "skylines" / "pano.npy", np.ones((3, 360), np.float16))
    rec = describe_part(tmp_path, "skylines/pano.npy", "abc")
    assert rec["shape"] == [3, 360] and rec["dtype"] == "float16" and rec["finite"] and rec["index"] == "abc"
    meta = {"id": "abc", "parts": [rec]}
    assert check_parts(tmp_path, meta, required=()) == []
    np.save(tmp_path / "skylines" / "pano.npy", np.full((3, 360), np.nan, np.float16))  # same size, NaN
    assert any("skylines/pano.npy" in p for p in check_parts(tmp_path, meta, required=()))


# -- `citygeo check` ---------------------------------------------------------------------------------------------
def test_check_tells_whole_from_broken(tiny_index, tmp_path, capsys):
    capsys.readouterr()
    assert cli(["check", tiny_index]) == 0
    err = capsys.readouterr().err
    assert "whole" in err and " s" in err and "parts" in err
    assert cli(["check", tiny_index, "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert doc["whole"] and doc["problems"] == [] and doc["parts"] >= 5 and doc["seconds"] >= 0
    broken = copy_index(tiny_index, tmp_path / "broken")
    model = broken / "descriptor" / "model.pt"
    b = bytearray(model.read_bytes())
    b[len(b) // 2] ^= 0xFF  # one flipped bit: the same size, another digest
    model.write_bytes(bytes(b))
    (broken / "database" / "views.parquet").write_bytes((broken / "database" / "views.parquet").read_bytes()[:100])
    assert cli(["check", broken]) == 2
    lines = capsys.readouterr().err.strip().splitlines()
    assert all(line.startswith(f"citygeo: error: {broken}: ") for line in lines)
    assert any("descriptor/model.pt" in line and "changed since the build" in line for line in lines)
    assert any("database/views.parquet" in line and "truncated" in line for line in lines)
    assert "broken" in lines[-1] and " s" in lines[-1]
    assert cli(["check", broken, "--json"]) == 2
    doc = json.loads(capsys.readouterr().out)
    assert not doc["whole"] and len(doc["problems"]) >= 2
    fails(capsys, ["check", tmp_path / "nothing"], "not a citygeo index")


# -- 1, 3, 5. damaged, mismatched and misdescribed indexes: refused at open, one line -----------------------------
def _shuffle(d: Path) -> None:
    a = np.load(d / "database/descriptors.npy")
    np.save(d / "database/descriptors.npy", a[::-1].copy())


def _nan(d: Path) -> None:
    a = np.load(d / "database/descriptors.npy")
    a[3] = np.nan
    np.save(d / "database/descriptors.npy", a)


def _width(d: Path) -> None:
    a = np.load(d / "database/descriptors.npy")
    np.save(d / "database/descriptors.npy", a[:, :64].copy())


def _truncate(rel: str):
    def cut(d: Path) -> None:
        p = d / rel
        p.write_bytes(p.read_bytes()[: len(p.read_bytes()) // 2])
    return cut


def _remove(rel: str):
    def rm(d: Path) -> None:
        p = d / rel
        shutil.rmtree(p) if p.is_dir() else p.unlink()
    return rm


def _other_database(d: Path) -> None:
    """Another index's database: the rows of this one, described again (other descriptors, same shapes)."""
    a = np.load(d / "database/descriptors.npy")
    rng = np.random.default_rng(1)
    b = a + rng.normal(0, 0.05, a.shape).astype(np.float32)
    np.save(d / "database/descriptors.npy", (b / np.linalg.norm(b, axis=1, keepdims=True)).astype(np.float32))


def _recorded_for_another(d: Path) -> None:
    edit_meta(d, lambda m: m["parts"][0].__setitem__("index", "0123456789abcdef"))


def _other_index_json(d: Path) -> None:
    """index.json of another index (another id) over these parts."""
    edit_meta(d, lambda m: m.__setitem__("id", "fedcba9876543210"))


DAMAGE = {
    "shuffled descriptors": (_shuffle, "database/descriptors.npy", "changed since the build"),
    "NaN descriptors": (_nan, "database/descriptors.npy", "not finite"),
    "descriptors of the wrong width": (_width, "database/descriptors.npy", "bytes"),
    "a database from another index": (_other_database, "database/descriptors.npy", "changed since the build"),
    "a part recorded for another index": (_recorded_for_another, "belongs to the index", "0123456789abcdef"),
    "index.json of another index": (_other_index_json, "belongs to the index", "fedcba9876543210"),
    "a threshold edited (0: everything localized)": (
        lambda d: edit_meta(d, lambda m: m["confidence"].__setitem__("threshold", 0.0)), "index.json",
        "changed since the build"),
    "a truncated views table": (_truncate("database/views.parquet"), "database/views.parquet", "truncated"),
    "a truncated descriptor network": (_truncate("descriptor/model.pt"), "descriptor/model.pt", "truncated"),
    "no descriptors": (_remove("database/descriptors.npy"), "database/descriptors.npy", "missing"),
    "no views table": (_remove("database/views.parquet"), "database/views.parquet", "missing"),
    "no descriptor network": (_remove("descriptor/model.pt"), "descriptor/model.pt", "missing"),
    "a tile file truncated": (_truncate("tiles/tile_0_0/aoi.json"), "tiles", "truncated"),
    "a tile mesh truncated": (_truncate("tiles/tile_0_0/mesh.npz"), "tiles", "truncated"),
    "a file added to a tile": (lambda d: (d / "tiles/tile_1_0/extra.bin").write_bytes(b"x"), "tiles", "files"),
}


@pytest.mark.parametrize("case", sorted(DAMAGE))
def test_a_damaged_index_is_refused_in_one_line(tiny_index, tmp_path, capsys, pngs, case):
    damage, *needles = DAMAGE[case]
    d = copy_index(tiny_index, tmp_path / "idx")
    damage(d)
    locate_fails(capsys, d, pngs, "refused", *needles)
    fails(capsys, ["queries", d, "-o", tmp_path / "q.parquet", "--n", "2"], str(d), *needles)
    assert cli(["check", d]) == 2
    assert any(n in capsys.readouterr().err for n in needles)


def test_descriptors_recorded_consistently_but_wrong_are_refused(tiny_index, tmp_path, capsys, pngs):
    """A hand-made index.json whose parts entry matches wrong descriptors: the counts and the network's width
    disagree, or the values are not finite."""
    d = copy_index(tiny_index, tmp_path / "idx")
    _width(d)
    edit_meta(d, lambda m: m["parts"].__setitem__(
        next(i for i, p in enumerate(m["parts"]) if p["path"] == "database/descriptors.npy"),
        describe_part(d, "database/descriptors.npy", m["id"])))
    locate_fails(capsys, d, pngs, "database/descriptors.npy", "shape [", "of 128 values")
    shutil.copy(tiny_index / "database/descriptors.npy", d / "database/descriptors.npy")
    _nan(d)
    edit_meta(d, lambda m: m["parts"].__setitem__(
        next(i for i, p in enumerate(m["parts"]) if p["path"] == "database/descriptors.npy"),
        describe_part(d, "database/descriptors.npy", m["id"])))
    locate_fails(capsys, d, pngs, "not finite")


# -- 2. index.json by type and range -------------------------------------------------------------------------------
FIELDS = {
    "a NaN threshold": (lambda m: m["confidence"].__setitem__("threshold", float("nan")), "confidence.threshold"),
    "a threshold above 1": (lambda m: m["confidence"].__setitem__("threshold", 1.5), "in [0, 1]"),
    "no camera": (lambda m: m.pop("camera"), "camera: missing"),
    "a camera width of text": (lambda m: m["camera"].__setitem__("width", "40"), "camera.width: '40'"),
    "a NaN field of view": (lambda m: m["camera"].__setitem__("fov_deg", float("nan")), "camera.fov_deg"),
    "an extent of three values": (lambda m: m["extent"].__setitem__("bbox", [1, 2, 3]), "extent.bbox"),
    "an inverted extent": (lambda m: m["extent"].__setitem__("bbox", [10, 10, 0, 0]), "minimum must be below"),
    "a CRS pyproj does not know": (lambda m: (m.__setitem__("crs", "EPSG:99999"), m.__setitem__("crs_wkt", None)),
                                   "crs: 'EPSG:99999', not a CRS"),
    "negative counts": (lambda m: m["counts"].__setitem__("descriptors", -3), "counts.descriptors"),
    "a tile count that disagrees": (lambda m: m["counts"].__setitem__("tiles", 7), "counts.tiles: 7"),
    "a tile path out of the index": (lambda m: m["tiles"][0].__setitem__("path", "../../etc"), "tiles[0].path"),
    "no parts": (lambda m: m.pop("parts"), "parts: missing"),
    "a grid step of zero": (lambda m: m["grid"].__setitem__("step", 0), "grid.step"),
}


@pytest.mark.parametrize("case", sorted(FIELDS))
def test_index_json_is_checked_field_by_field(tiny_index, tmp_path, capsys, pngs, case):
    change, needle = FIELDS[case]
    d = copy_index(tiny_index, tmp_path / "idx")
    edit_meta(d, change)
    locate_fails(capsys, d, pngs, "index.json", needle)


def test_every_wrong_field_is_named(tiny_index):
    meta = json.loads((tiny_index / "index.json").read_text())
    assert index_problems(meta) == []
    for k in ("camera", "extent", "grid", "counts"):
        meta.pop(k)
    meta["confidence"]["threshold"] = float("inf")
    problems = index_problems(meta)
    for needle in ("camera: missing", "extent: missing", "grid: missing", "counts: missing", "confidence.threshold"):
        assert any(p.startswith(needle) for p in problems), (needle, problems)


def test_the_schema_knows_every_retrieval_backend():
    from citygeo.index_schema import RETRIEVAL_BACKENDS
    from learn.place_index import BACKENDS

    assert RETRIEVAL_BACKENDS == BACKENDS


def test_damaged_index_json_is_one_line(tiny_index, tmp_path, capsys, pngs):
    d = copy_index(tiny_index, tmp_path / "idx")
    (d / "index.json").write_text((d / "index.json").read_text()[:300])
    locate_fails(capsys, d, pngs, "index.json", "unreadable")
    (d / "index.json").write_text("[1, 2]")
    locate_fails(capsys, d, pngs, "not a citygeo index")


# -- 3. queries no camera could give ---------------------------------------------------------------------------------
def test_tiny_query_images_are_refused(tiny_index, capsys, pngs):
    fails(capsys, ["locate", tiny_index, "--edges", pngs["e1"], "--faces", pngs["f1"], "-q"], "--edges", "1x1 pixels",
          "at least 32x24")
    from citygeo.images import read_image

    with pytest.raises(CityGeoError, match="at least 32x24"):
        read_image(pngs["e1"])
    assert read_image(pngs["e"]).pixels.shape == (30, 40)


def test_a_truncated_zarr_chunk_is_one_line(tmp_path):
    from helpers.datasets import make_dataset

    from render.store import open_dataset

    ds_dir = make_dataset(tmp_path / "ds")
    ds = open_dataset(ds_dir)
    views = ds.poses["view"].to_numpy()
    views = views[views >= 0]
    chunk = sorted((ds_dir / "images.zarr" / "edges").rglob("c/*/*/*"))[0]
    chunk.write_bytes(chunk.read_bytes()[:7])
    with pytest.raises(CityGeoError, match="damaged image store.*corrupt chunk"):
        open_dataset(ds_dir).read("edges", views)


# -- 4. areas checked before work -------------------------------------------------------------------------------------
AREAS = {
    "latitude 95": (["--bbox-wgs84", "13.39,52.49,13.41,95"], "latitude 95 (north) is beyond ±90"),
    "latitude first": (["--bbox-wgs84", "35.6,139.6,35.7,139.8"],
                       "looks like latitude first: give 139.6,35.6,139.8,35.7"),
    "west east of east": (["--bbox-wgs84", "13.41,52.49,13.39,52.5"], "west 13.41 is not below east 13.39"),
    "a country": (["--bbox-wgs84", "5,45,15,55"], "larger than the 25 km² limit", "--max-area"),
    "a large model-CRS box": (["--bbox", "300000,5700000,400000,5800000"], "10,000.00 km²"),
    "below --max-area": (["--bbox", TINY_INDEX_BBOX, "--max-area", "0.001"], "km², larger than the 0.001 km² limit"),
    "no building": (["--bbox", "391000,5817000,391020,5817020"], "holds no building"),
    "far from the data": (["--bbox-wgs84", "13.0,52.0,13.01,52.01"], "holds no building"),
    "Berlin latitude first": (["--bbox-wgs84", "52.4995,13.3995,52.5,13.4005"], "holds no building",
                              "other way round (--bbox-wgs84 13.3995,52.4995,13.4005,52.5) it does"),
}


@pytest.mark.parametrize("case", sorted(AREAS))
def test_an_impossible_area_is_refused_and_leaves_nothing(tmp_path, capsys, case):
    flags, *needles = AREAS[case]
    out = tmp_path / "idx"
    fails(capsys, ["index", SAMPLE, "-o", out, *flags, "--preset", "demo", "-q"], *needles)
    assert not out.exists()
    empty = tmp_path / "empty"
    empty.mkdir()  # the user's empty folder: kept, and kept empty
    fails(capsys, ["index", SAMPLE, "-o", empty, *flags, "--preset", "demo", "-q"], *needles)
    assert empty.is_dir() and os.listdir(empty) == []


def test_tiles_take_max_area(tmp_path, capsys):
    fails(capsys, ["tiles", SAMPLE, "-o", tmp_path / "t", "--bbox-wgs84", "5,45,15,55"], "larger than the 25 km²")
    fails(capsys, ["tiles", SAMPLE, "-o", tmp_path / "t", "--bbox", TINY_INDEX_BBOX, "--max-area", "0.001"],
          "larger than the 0.001 km²")
    fails(capsys, ["tiles", SAMPLE, "-o", tmp_path / "t", "--bbox-wgs84", "13.39,52.49,13.41,95"], "beyond ±90")
    assert not (tmp_path / "t").exists()


def test_a_failed_build_leaves_nothing_it_created(tmp_path, capsys, monkeypatch):
    import locate.index.build as build

    def boom(*a, **k):
        raise CityGeoError("the views stage failed")

    monkeypatch.setattr(build, "views_stage", boom)
    out = tmp_path / "idx"
    fails(capsys, ["index", SAMPLE, "-o", out, *TINY_INDEX_FLAGS], "the views stage failed")
    assert not out.exists()


# -- 6. interruption and two builds at once --------------------------------------------------------------------------
@pytest.mark.timeout(1800)  # a build interrupted six times, then finished: about two builds' work
def test_ctrl_c_at_each_stage_leaves_a_folder_that_resumes(tmp_path, capsys, monkeypatch, tiny_index):
    """Ctrl-C as each stage finishes its work (the worst moment: done, not yet recorded), then a rerun: the index
    completes, is whole, and equals an uninterrupted build in what it holds."""
    from locate.index.settings import STAGES, Build

    real = Build.record
    out = tmp_path / "idx"
    for stage in STAGES:
        def record(self, name, *a, _stage=stage, **k):
            if name == _stage:
                raise KeyboardInterrupt
            return real(self, name, *a, **k)

        monkeypatch.setattr(Build, "record", record)
        assert cli(["index", SAMPLE, "-o", out, *TINY_INDEX_FLAGS]) == 130, stage
        assert out.is_dir() and not read_json_complete(out), stage
    monkeypatch.setattr(Build, "record", real)
    assert cli(["index", SAMPLE, "-o", out, *TINY_INDEX_FLAGS]) == 0
    assert cli(["check", out]) == 0
    meta, ref = read_index(out), read_index(tiny_index)
    assert meta["id"] == ref["id"] and meta["counts"] == ref["counts"]
    got = {p["path"]: p for p in meta["parts"]}
    want = {p["path"]: p for p in ref["parts"]}
    assert set(got) == set(want)
    assert got["database/views.parquet"]["sha256"] == want["database/views.parquet"]["sha256"]  # the same views


def read_json_complete(out: Path) -> bool:
    return bool(json.loads((out / "index.json").read_text()).get("complete"))


def test_a_second_build_into_the_same_folder_is_refused(tiny_index, tmp_path, capsys):
    from locate.index.guard import BuildLock

    d = copy_index(tiny_index, tmp_path / "idx")
    before = (d / "index.json").read_bytes()
    with BuildLock(d / ".build", d):  # a build holds the folder (the lock is the kernel's: per open file)
        holder = json.loads((d / ".build" / "lock.json").read_text())
        assert holder["pid"] == os.getpid()
        fails(capsys, ["index", SAMPLE, "-o", d, *TINY_INDEX_FLAGS], str(d), "another `citygeo index`",
              f"pid {os.getpid()}")
        assert (d / "index.json").read_bytes() == before
    # a lock left by a process that is gone (its pid in the file, no one holding it) is taken over
    (d / ".build" / "lock.json").write_text(json.dumps({"pid": 2**22 + 12345, "host": "x", "started": 0}))
    assert cli(["index", SAMPLE, "-o", d, *TINY_INDEX_FLAGS]) == 0
    assert (d / "index.json").read_bytes() == before
