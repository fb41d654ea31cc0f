"""``citygeo queries`` and ``citygeo render --poses`` on the real Berlin sample."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest
from helpers.bundles import berlin_bundle

from citygeo.bundle import read_bundle
from citygeo.queries import footprint_union, free_space_poses, inside_footprints, write_poses
from pipeline.cli import main as cli


@pytest.fixture(scope="module")
def aoi(tmp_path_factory):
    return berlin_bundle(tmp_path_factory)


def test_free_space_poses(aoi):
    b = read_bundle(aoi)
    p = free_space_poses(b, 300, seed=3)
    (ox, oy), (w, h) = b.origin, b.size
    assert list(p.columns) == ["pose", "x", "y", "z", "yaw_deg", "pitch_deg"]
    assert ((p.x >= ox) & (p.x <= ox + w) & (p.y >= oy) & (p.y <= oy + h)).all()
    assert not inside_footprints(footprint_union(b), p.x, p.y).any()
    assert ((p.yaw_deg >= 0) & (p.yaw_deg < 360)).all() and p.yaw_deg.std() > 60
    assert ((p.pitch_deg >= 0) & (p.pitch_deg <= 12)).all() and p.pitch_deg.std() > 2
    assert np.allclose(p.z, 1.7)
    assert p.equals(free_space_poses(b, 300, seed=3))
    assert not np.allclose(p.x, free_space_poses(b, 300, seed=4).x)
    j = free_space_poses(b, 300, seed=3, z_jitter=0.5)
    assert (np.abs(j.z - 1.7) <= 0.5).all() and j.z.std() > 0.1


def test_queries_cli_and_render_poses(aoi, tmp_path, capsys):
    import geopandas as gpd

    from render.store import open_dataset

    out = tmp_path / "q.parquet"
    assert cli(["queries", str(aoi), "-o", str(out), "--n", "12", "--seed", "1"]) == 0
    table = gpd.read_parquet(out)
    assert len(table) == 12 and table.crs.to_epsg() == 25833
    # one grid pose among them (z left out), to compare with the grid's own render
    b = read_bundle(aoi)
    grid = b.poses()
    g = grid[grid.valid & (grid.split == "train")].iloc[[5]]
    both = pd.concat([pd.DataFrame(table.drop(columns="geometry")),
                      g[["x", "y", "yaw_deg", "pitch_deg"]].assign(pose=99)], ignore_index=True)
    both = both.drop(columns="z")
    write_poses(both, b, tmp_path / "q2.parquet")
    ds_dir = tmp_path / "ds"
    assert cli(["render", str(aoi), "--poses", str(tmp_path / "q2.parquet"), "-o", str(ds_dir), "--size", "40x30",
                "--quiet"]) == 0
    ds = open_dataset(ds_dir)
    cols = list(ds.poses.columns)
    assert cols[:7] == ["pose", "x", "y", "yaw_deg", "heading_deg", "pitch_deg", "z"]  # heading beside the yaw
    assert {"view", "valid", "reason", "edge_count", "sky_top_fraction"} <= set(cols)
    assert np.allclose(ds.poses.z, 1.7) and len(ds.poses) == 13
    # the same pose through the grid render: identical images
    grid_dir = tmp_path / "grid"
    from render.run import render_aoi

    render_aoi(aoi, grid_dir, image_size_px=(40, 30), split="train", progress=False)
    gds = open_dataset(grid_dir)
    gv = int(gds.poses.set_index("pose").loc[int(g["pose"].iloc[0]), "view"])
    qv = int(ds.poses.set_index("pose").loc[99, "view"])
    for ch in ("edges", "faces", "depth"):
        assert np.array_equal(ds.read(ch, [qv])[0], gds.read(ch, [gv])[0])


def _errors(capsys) -> str:
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("citygeo: error:"), err
    return err[0]


def test_bad_inputs(aoi, tmp_path, capsys):
    b = read_bundle(aoi)
    out = tmp_path / "q.parquet"
    assert cli(["queries", str(aoi), "-o", str(out), "--n", "0"]) == 2
    assert "--n 0" in _errors(capsys) and not out.exists()
    # NaN pose: nothing rendered, no dataset left behind
    p = free_space_poses(b, 4, seed=0)
    p.loc[2, "yaw_deg"] = np.nan
    write_poses(p, b, tmp_path / "nan.parquet")
    assert cli(["render", str(aoi), "--poses", str(tmp_path / "nan.parquet"), "-o", str(tmp_path / "d1")]) == 2
    assert "yaw_deg" in _errors(capsys) and not (tmp_path / "d1" / "render.json").exists()
    # poses in another CRS
    import geopandas as gpd
    import shapely

    p = free_space_poses(b, 4, seed=0)
    gpd.GeoDataFrame(p, geometry=shapely.points(p.x, p.y), crs="EPSG:4326").to_parquet(tmp_path / "wgs.parquet")
    assert cli(["render", str(aoi), "--poses", str(tmp_path / "wgs.parquet"), "-o", str(tmp_path / "d2")]) == 2
    assert "CRS" in _errors(capsys) and not (tmp_path / "d2" / "render.json").exists()
    # a table without pose columns, and an empty one
    pd.DataFrame({"x": [1.0]}).to_parquet(tmp_path / "cols.parquet")
    assert cli(["render", str(aoi), "--poses", str(tmp_path / "cols.parquet"), "-o", str(tmp_path / "d3")]) == 2
    assert "lacks" in _errors(capsys)
    p.iloc[:0].to_parquet(tmp_path / "empty.parquet")
    assert cli(["render", str(aoi), "--poses", str(tmp_path / "empty.parquet"), "-o", str(tmp_path / "d4")]) == 2
    assert "empty" in _errors(capsys)


def test_inside_building_pose_not_rendered(aoi, tmp_path):
    from render.run import render_aoi
    from render.store import open_dataset

    b = read_bundle(aoi)
    (ox, oy), (w, h) = b.origin, b.size  # a pose table must lie in the AOI's extent: a building inside it
    c = next(pt for pt in b.buildings().geometry.representative_point()
             if ox <= pt.x <= ox + w and oy <= pt.y <= oy + h)
    p = pd.concat([free_space_poses(b, 3, seed=2),
                   pd.DataFrame({"pose": [7], "x": [c.x], "y": [c.y], "z": [1.7], "yaw_deg": [0.0],
                                 "pitch_deg": [0.0]})], ignore_index=True)
    write_poses(p, b, tmp_path / "p.parquet")
    render_aoi(aoi, tmp_path / "ds", image_size_px=(40, 30), poses=tmp_path / "p.parquet", progress=False)
    t = open_dataset(tmp_path / "ds").poses.set_index("pose")
    assert t.loc[7, "view"] == -1 and t.loc[7, "reason"] == "inside_building" and not t.loc[7, "valid"]
