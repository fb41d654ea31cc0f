"""``citygeo tiles``: tiles equal ``citygeo aoi`` bundles, one read pass, resume, errors, other formats."""

from __future__ import annotations

import json
from dataclasses import replace

import numpy as np
import pytest

from citygeo import tile_spill
from citygeo import tiles as tiles_mod
from citygeo.aoi import GridOptions, build_aoi
from citygeo.bundle import read_bundle
from citygeo.crs import to_wgs84
from citygeo.errors import CityGeoError
from citygeo.tiles import TileGrid, make_tiles, read_tiles
from pipeline.cli import main as cli

BBOX = (391450.0, 5817830.0, 391530.0, 5817870.0)  # 2 x 1 tiles of 40 m in Kreuzberg
GRID = GridOptions(preset="demo", yaw_step=90.0, pitch=(0.0,), margin=80.0)
MESH_KEYS = ("vertices", "triangles", "tri_facet", "facet_building", "facet_class")


@pytest.fixture(scope="module")
def tiled(berlin_sample, tmp_path_factory):
    out = tmp_path_factory.mktemp("tiles") / "kreuzberg"
    index = make_tiles([berlin_sample], out, bbox=BBOX, tile=40.0, options=GRID)
    return out, index


def _same_bundle(a, b) -> None:
    ba, bb = read_bundle(a), read_bundle(b)
    assert ba.meta["counts"] == bb.meta["counts"]
    assert ba.meta["origin"] == bb.meta["origin"] and ba.meta["size"] == bb.meta["size"]
    ma, mb = ba.mesh(), bb.mesh()
    for k in MESH_KEYS:
        assert np.array_equal(getattr(ma, k), getattr(mb, k)), k
    pa, pb = ba.poses().drop(columns="geometry"), bb.poses().drop(columns="geometry")
    assert pa.equals(pb)


def test_index_and_tiles_equal_aoi_bundles(tiled, berlin_sample, tmp_path):
    out, index = tiled
    assert read_tiles(out)["format"] == "citygeo-tiles"
    assert index["crs"] == "EPSG:25833" and (index["nx"], index["ny"]) == (2, 1) and index["grid_joins"]
    assert [t["name"] for t in index["tiles"]] == ["tile_0_0", "tile_1_0"]
    assert not (out / ".spill").exists()
    for t in index["tiles"]:
        meta = json.loads((out / t["name"] / "aoi.json").read_text())
        assert meta["tile"]["name"] == t["name"] and meta["size"] == [40.0, 40.0]
        assert meta["sources"][0]["sha256"] == index["sources"][0]["sha256"]
        ref = tmp_path / t["name"]
        x, y = t["origin"]
        build_aoi([berlin_sample], ref, center_xy=(x + 20, y + 20), size_m=(40.0, 40.0), options=GRID)
        _same_bundle(out / t["name"], ref)
    assert index["counts"]["train_poses_valid"] == sum(t["train_poses_valid"] for t in index["tiles"])
    assert index["peak_rss_mb"] > 0


def test_small_spill_buffer_and_jobs_give_the_same_tiles(tiled, berlin_sample, tmp_path, monkeypatch):
    out, _ = tiled
    monkeypatch.setattr(tile_spill, "SPILL_BUFFER_BYTES", 1000)  # flush after about every building
    index = make_tiles([berlin_sample], tmp_path / "t", bbox=BBOX, tile=40.0, options=GRID, jobs=2)
    for t in index["tiles"]:
        _same_bundle(tmp_path / "t" / t["name"], out / t["name"])


def test_resume(berlin_sample, tmp_path, monkeypatch):
    out = tmp_path / "t"
    real = tiles_mod.build_tile
    calls = []

    def fail_second(job):
        calls.append(job["tile_entry"]["name"])
        if len(calls) == 2:
            raise KeyboardInterrupt
        return real(job)

    monkeypatch.setattr(tiles_mod, "build_tile", fail_second)
    with pytest.raises(KeyboardInterrupt):
        make_tiles([berlin_sample], out, bbox=BBOX, tile=40.0, options=GRID)
    assert (out / "tile_0_0" / "aoi.json").is_file() and not (out / "tile_1_0").exists()
    assert not (out / "tiles.json").exists() and (out / ".spill" / "plan.json").is_file()

    def no_read(*a, **k):
        raise AssertionError("the finished read pass ran again")

    monkeypatch.setattr(tiles_mod, "_read_pass", no_read)
    built = []
    monkeypatch.setattr(tiles_mod, "build_tile", lambda job: built.append(job["tile_entry"]["name"]) or real(job))
    index = make_tiles([berlin_sample], out, bbox=BBOX, tile=40.0, options=GRID)
    assert built == ["tile_1_0"] and len(index["tiles"]) == 2 and not (out / ".spill").exists()
    stamp = (out / "tile_0_0" / "aoi.json").stat().st_mtime_ns
    built.clear()
    assert make_tiles([berlin_sample], out, bbox=BBOX, tile=40.0, options=GRID)["tiles"] == index["tiles"]
    assert built == [] and (out / "tile_0_0" / "aoi.json").stat().st_mtime_ns == stamp
    # other settings into the same folder: refused, unless --overwrite
    monkeypatch.undo()
    with pytest.raises(CityGeoError, match="other sources or settings"):
        make_tiles([berlin_sample], out, bbox=BBOX, tile=40.0, options=replace(GRID, yaw_step=45.0))
    index = make_tiles([berlin_sample], out, bbox=BBOX, tile=40.0, options=replace(GRID, yaw_step=45.0), overwrite=True)
    assert index["grid"]["yaw_step"] == 45.0


def test_bbox_wgs84_and_margin_only_tiles(tiled, berlin_sample, tmp_path):
    out, index = tiled
    from pyproj import CRS

    w, s, e, n = to_wgs84(CRS.from_epsg(25833)).transform_bounds(*BBOX)
    got = make_tiles([berlin_sample], tmp_path / "w", bbox_wgs84=(w, s, e, n), tile=40.0, options=GRID)
    assert got["crs"] == "EPSG:25833" and got["nx"] * got["ny"] >= 2
    assert np.allclose(got["origin"], BBOX[:2], atol=1.0)
    # east of the data: the tiles there have margin buildings at most, and are not built
    x0, y0, x1, y1 = index["extent"]
    east = make_tiles([berlin_sample], tmp_path / "e", bbox=(x1 - 20, y0, x1 + 100, y1), tile=120.0, options=GRID)
    assert len(east["tiles"]) >= 1 and east["tiles_margin_only"] >= 1
    assert len(east["tiles"]) + east["tiles_margin_only"] + east["tiles_empty"] == east["nx"] * east["ny"]


@pytest.mark.parametrize(("source", "bbox", "tile", "crs"), [
    ("rotterdam_subset_lod2.city.json.gz", (90450.0, 435600.0, 91050.0, 436050.0), 200.0, "EPSG:28992"),
    ("berlin_mitte_leipziger.osm.pbf", (390800.0, 5818800.0, 390900.0, 5818850.0), 50.0, None),
    ("delft_3dfier_testarea.obj.gz", (84900.0, 447500.0, 85000.0, 447550.0), 50.0, "EPSG:28992"),
])
def test_other_formats_equal_aoi_bundles(data_dir, tmp_path, source, bbox, tile, crs):
    grid = replace(GRID, margin=60.0)
    index = make_tiles([data_dir / source], tmp_path / "t", bbox=bbox, tile=tile, options=replace(grid, crs=crs))
    assert index["tiles"]
    for t in index["tiles"]:
        x, y = t["origin"]
        build_aoi([data_dir / source], tmp_path / t["name"], center_xy=(x + tile / 2, y + tile / 2),
                  size_m=(tile, tile),
                  options=replace(grid, crs=crs or index["crs"]))
        _same_bundle(tmp_path / "t" / t["name"], tmp_path / t["name"])


def test_grid_routing():
    g = TileGrid.cover((0.0, 0.0, 100.0, 50.0), 40.0)
    assert (g.nx, g.ny) == (3, 2)
    assert g.touching((41.0, 1.0, 42.0, 2.0), 0.0) == [(1, 0)]
    assert g.touching((40.0, 1.0, 40.0, 2.0), 0.0) == [(0, 0), (1, 0)]  # on the border: both
    assert set(g.touching((41.0, 1.0, 42.0, 2.0), 5.0)) == {(0, 0), (1, 0)}
    assert g.touching((60.0, 20.0, 61.0, 21.0), 5.0) == [(1, 0)]
    assert set(g.touching((41.0, 36.0, 42.0, 37.0), 5.0)) == {(1, 0), (1, 1), (0, 0), (0, 1)}
    assert g.touching((500.0, 500.0, 501.0, 501.0), 10.0) == []


def test_cli_and_errors(berlin_sample, tmp_path, capsys):
    out = tmp_path / "c"
    opts = ["--tile", "40", "--preset", "demo", "--yaw-step", "90", "--pitch", "0", "--margin", "50"]
    args = ["tiles", str(berlin_sample), "-o", str(out), *opts]
    assert cli([*args, "--bbox", ",".join(map(str, BBOX))]) == 0
    assert "2 of 2x1 tiles of 40 m built" in capsys.readouterr().err
    for bad, msg in [("--bbox=1,2,3", "four numbers"), ("--bbox=5,0,1,1", "minimum must be below"),
                     ("--bbox=0,0,100,100", "no buildings inside the area"),
                     ("--bbox-wgs84=200,0,201,1", "not W,S,E,N")]:
        assert cli(["tiles", str(berlin_sample), "-o", str(tmp_path / "bad"), *opts, bad]) == 2
        assert msg in capsys.readouterr().err
    assert not (tmp_path / "bad").exists()
    assert cli([*args, "--bbox", ",".join(map(str, BBOX)), "--tile", "-5"]) == 2
    assert "positive" in capsys.readouterr().err
    assert cli(["tiles", str(tmp_path / "missing.gml"), "-o", str(out), "--bbox", "0,0,1,1"]) == 2
    assert "no such file" in capsys.readouterr().err


def test_tiles_format_gpkg(berlin_sample, tmp_path):
    import geopandas as gpd

    out = tmp_path / "t"
    assert cli(["tiles", str(berlin_sample), "-o", str(out), "--bbox", ",".join(map(str, BBOX)), "--tile", "40",
                "--preset", "demo", "--yaw-step", "90", "--pitch", "0", "--margin", "80", "--format", "gpkg",
                "--quiet"]) == 0
    index = read_tiles(out)
    for t in index["tiles"]:
        g = gpd.read_file(out / t["path"] / "poses.gpkg", engine="pyogrio")
        assert g.crs.to_epsg() == 25833 and len(g) == len(gpd.read_parquet(out / t["path"] / "poses.parquet"))
