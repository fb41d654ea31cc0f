"""The AOI bundle from the real Berlin sample: crop, grid, in-building marks, files, bad input."""

from __future__ import annotations

import json

import geopandas as gpd
import numpy as np
import pytest
import shapely
from helpers.bundles import BERLIN_CENTER

from citygeo import aoi as aoi_mod
from citygeo.aoi import GridOptions, build_aoi
from citygeo.bundle import read_bundle
from citygeo.city import SurfaceClass
from citygeo.errors import CityGeoError, CRSError
from pipeline.cli import main as cli

CENTER = BERLIN_CENTER


@pytest.fixture(scope="module")
def bundle(berlin_sample, tmp_path_factory):
    out = tmp_path_factory.mktemp("aoi") / "kreuzberg"
    build_aoi([berlin_sample], out, center_xy=CENTER, size_m=(100.0, 60.0), options=GridOptions(preset="demo"),
              plot=True)
    return read_bundle(out)


def test_bundle_contract(bundle, berlin_sample):
    meta = json.loads((bundle.root / "aoi.json").read_text())
    assert meta["crs"] == "EPSG:25833"
    assert meta["origin"] == [CENTER[0] - 50, CENTER[1] - 30] and meta["size"] == [100.0, 60.0]
    assert meta["grid"]["step"] == 10.0 and meta["grid"]["yaw_step"] == 5.0
    assert meta["grid"]["pitch"] == [0, 3, 6, 9, 12, 15]
    src = meta["sources"][0]
    assert src["format"] == "citygml" and len(src["sha256"]) == 64 and src["counts"]["polygons"] == 3080
    c = meta["counts"]
    for key in ("buildings", "facets", "triangles", "positions", "positions_valid", "train_poses", "test_poses"):
        assert key in c
    assert c["train_poses"] == 11 * 7 * 72 * 6 and c["test_poses"] == 10 * 6 * 72 * 5
    assert 0 < c["positions_valid"] < c["positions"]
    assert (bundle.root / "sampling_map.png").stat().st_size > 10_000
    assert (bundle.root / "mesh.ply").is_file()


def test_poses_and_buildings_tables(bundle):
    poses = gpd.read_parquet(bundle.root / "poses.parquet")
    assert poses.crs.to_epsg() == 25833
    for col in ("split", "ix", "iy", "iyaw", "ipitch", "x", "y", "z", "yaw_deg", "pitch_deg", "valid", "reason"):
        assert col in poses.columns
    assert set(poses.reason.unique()) == {"", "inside_building"}
    assert (poses.valid == (poses.reason == "")).all()
    assert np.allclose(poses.geometry.x, poses.x) and np.allclose(poses.geometry.y, poses.y)
    b = gpd.read_parquet(bundle.root / "buildings.parquet")
    assert {"building_id", "source_id", "height"} <= set(b.columns) and b.crs.to_epsg() == 25833
    assert (b.height > 0).all() and b.in_aoi.sum() > 0
    # every kept building reaches within the margin of the AOI
    box = shapely.box(CENTER[0] - 50, CENTER[1] - 30, CENTER[0] + 50, CENTER[1] + 30).buffer(300.0)
    assert shapely.intersects(b.geometry.values, box).all()


def test_in_building_marks(bundle):
    poses = bundle.poses()
    b = bundle.buildings()
    union = shapely.union_all(b.geometry.values)
    pos = poses.drop_duplicates(["split", "ix", "iy"])
    truth = shapely.intersects_xy(union, pos.x.to_numpy(), pos.y.to_numpy())
    assert ((pos.reason == "inside_building").to_numpy() == truth).all()
    # points known to be inside (a footprint's representative point) and outside (far from all)
    city_pts = np.array([g.representative_point().coords[0] for g in b.geometry.values])
    inside = aoi_mod.inside_buildings(_city(bundle), city_pts[:, 0], city_pts[:, 1])
    assert inside.all()
    far = aoi_mod.inside_buildings(_city(bundle), np.array([CENTER[0] + 5000.0]), np.array([CENTER[1]]))
    assert not far.any()


def _city(bundle):
    class _C:  # the in-building test needs only the footprints
        buildings = [type("B", (), {"footprint": g}) for g in bundle.buildings().geometry.values]

    return _C()


def test_mesh_local_and_ground(bundle):
    mesh = bundle.mesh()
    assert mesh.facet_building[mesh.ground_facet] == -1
    assert mesh.facet_class[mesh.ground_facet] == SurfaceClass.GROUND
    assert (mesh.tri_facet == mesh.ground_facet).sum() == 2
    bverts = mesh.vertices[np.unique(mesh.triangles[mesh.tri_facet != mesh.ground_facet])]
    assert abs(bverts[:, 2].min()) < 1e-3  # terrain flattened: buildings stand on z = 0
    assert abs(bverts[:, 0]).max() < 2000 and abs(bverts[:, 1]).max() < 2000  # local coordinates
    # ground surfaces of the model are not in the render mesh (they would z-fight with the plane)
    assert not (mesh.facet_class[:-1] == SurfaceClass.GROUND).any()


def test_center_latlon_equals_center_xy(berlin_sample, tmp_path):
    from pyproj import Transformer

    lon, lat = Transformer.from_crs("EPSG:25833", "EPSG:4326", always_xy=True).transform(*CENTER)
    m = build_aoi([berlin_sample], tmp_path / "a", center=(lat, lon), size_m=(40.0, 40.0),
                  options=GridOptions(preset="demo"))
    assert np.allclose(m["center"], CENTER, atol=1e-3)


def test_terrain_keep(berlin_sample, tmp_path):
    m = build_aoi([berlin_sample], tmp_path / "k", center_xy=CENTER, size_m=(40.0, 40.0),
                  options=GridOptions(preset="demo", terrain="keep"))
    poses = read_bundle(tmp_path / "k").poses()
    assert m["terrain"] == "keep" and m["z_offset"] > 20  # Berlin ground is ~30-40 m above sea level
    assert (poses.z >= 1.7 - 1e-6).all() and poses.z.std() >= 0


def test_aoi_outside_the_data(berlin_sample, tmp_path):
    with pytest.raises(CityGeoError, match="does not overlap"):
        build_aoi([berlin_sample], tmp_path / "x", center_xy=(0.0, 0.0), size_m=(100.0, 100.0))
    assert not (tmp_path / "x").exists()


def test_missing_crs_says_how(data_dir, tmp_path):
    with pytest.raises(CRSError, match="--crs"):
        build_aoi([data_dir / "delft_3dfier_testarea.obj.gz"], tmp_path / "d", center_xy=(85000.0, 446000.0),
                  size_m=(100.0, 100.0))


def test_interrupted_build_leaves_nothing(berlin_sample, tmp_path, monkeypatch):
    def boom(*a, **k):
        raise KeyboardInterrupt

    monkeypatch.setattr(aoi_mod, "_poses_frame", boom)
    with pytest.raises(KeyboardInterrupt):
        build_aoi([berlin_sample], tmp_path / "i", center_xy=CENTER, size_m=(40.0, 40.0),
                  options=GridOptions(preset="demo"))
    assert not (tmp_path / "i").exists()
    assert not list(tmp_path.iterdir())  # no partial folder left behind either


def test_rebuild_replaces_atomically(berlin_sample, tmp_path):
    out = tmp_path / "r"
    build_aoi([berlin_sample], out, center_xy=CENTER, size_m=(40.0, 40.0), options=GridOptions(preset="demo"))
    build_aoi([berlin_sample], out, center_xy=CENTER, size_m=(20.0, 20.0), options=GridOptions(preset="demo"))
    assert read_bundle(out).meta["size"] == [20.0, 20.0]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["r"]


def test_incomplete_bundle_is_refused(tmp_path):
    (tmp_path / "b").mkdir()
    (tmp_path / "b" / "mesh.npz").write_bytes(b"")
    with pytest.raises(CityGeoError, match="incomplete"):
        read_bundle(tmp_path / "b")
    with pytest.raises(CityGeoError, match="no such"):
        read_bundle(tmp_path / "nope")


def test_cli_aoi_and_errors(berlin_sample, tmp_path, capsys):
    rc = cli(["aoi", str(berlin_sample), "-o", str(tmp_path / "c"), "--center-xy", "391490,5817850",
              "--size", "30x20", "--preset", "demo", "--step", "10", "--yaw-step", "45", "--pitch", "0,6,12"])
    assert rc == 0
    meta = read_bundle(tmp_path / "c").meta
    assert meta["grid"]["yaw_step"] == 45 and meta["grid"]["pitch"] == [0, 6, 12]
    assert meta["counts"]["train_poses"] == 4 * 3 * 8 * 3
    c = meta["counts"]
    inside = 1 - c["train_poses_valid"] / c["train_poses"]
    cap = capsys.readouterr()  # human text on stderr, nothing on stdout without --json
    assert f"valid share by rule (train poses): inside building {inside:.1%} rejected" in cap.err and cap.out == ""
    rc = cli(["aoi", str(berlin_sample), "-o", str(tmp_path / "e"), "--center-xy", "0,0", "--size", "30"])
    err = capsys.readouterr().err
    assert rc == 2 and "does not overlap" in err and "Traceback" not in err
    rc = cli(["aoi", str(tmp_path / "missing.gml"), "-o", str(tmp_path / "e"), "--center-xy", "0,0",
              "--size", "30"])
    assert rc == 2 and "missing.gml" in capsys.readouterr().err
    rc = cli(["aoi", str(berlin_sample), "-o", str(tmp_path / "e"), "--center-xy", "1,2", "--size", "-3"])
    assert rc == 2 and "bad size" in capsys.readouterr().err
