"""``citygeo render --poses`` with per-pose ``roll_deg``, ``fov_deg``, ``z`` and ``k1`` columns on the real
Berlin sample: kept in the dataset's poses, each view rendered with its own camera, and found again by the
scorer at that roll and field of view (the round trip of issue 19)."""

from __future__ import annotations

import json

import numpy as np
import pandas as pd
import pytest
from helpers.bundles import berlin_bundle
from helpers.cli import fails

from citygeo.bundle import read_bundle
from citygeo.queries import free_space_poses, write_poses
from pipeline.cli import main as cli
from render.camera import Camera, CameraPoses

SIZE = (48, 36)


@pytest.fixture(scope="module")
def aoi(tmp_path_factory):
    return berlin_bundle(tmp_path_factory)


@pytest.fixture(scope="module")
def photo_like(aoi, tmp_path_factory):
    """Six poses with their own roll, field of view, height and (two of them) distortion, rendered."""
    root = tmp_path_factory.mktemp("posecam")
    b = read_bundle(aoi)
    t = free_space_poses(b, 6, seed=21)
    t["roll_deg"] = [0.0, 5.0, -4.0, 8.0, -9.5, 2.0]
    t["fov_deg"] = [60.0, 52.0, 71.0, 65.0, 58.0, 74.0]
    t["z"] = [1.7, 2.1, 1.3, 1.9, 1.6, 2.2]
    t["k1"] = [0.0, 0.0, 0.0, 0.0, -0.08, 0.09]
    write_poses(t, b, root / "q.parquet")
    assert cli(["render", str(aoi), "--poses", str(root / "q.parquet"), "-o", str(root / "ds"), "--size",
                f"{SIZE[0]}x{SIZE[1]}", "--quiet"]) == 0
    return root, t


def test_camera_columns_are_kept_and_used(aoi, photo_like):
    from render.compare import HypothesisScorer
    from render.scene import CityScene
    from render.store import open_dataset

    root, t = photo_like
    ds = open_dataset(root / "ds")
    p = ds.poses.sort_values("view")
    for c in ("roll_deg", "fov_deg", "z", "k1"):
        assert np.allclose(p[c].to_numpy(), t[c].to_numpy()), c
    meta = json.loads((root / "ds" / "render.json").read_text())
    assert meta["camera_columns"] == ["roll_deg", "fov_deg", "k1"] and meta["fov_deg"] == 60.0
    b = read_bundle(aoi)
    sc = HypothesisScorer(CityScene(b.mesh()), Camera(*SIZE, 60.0))
    views = CameraPoses.from_table(p, b.origin)
    edges, faces = sc.render(views)
    assert np.array_equal(edges, ds.read("edges", p["view"].to_numpy()))
    assert np.array_equal(faces, ds.read("faces", p["view"].to_numpy()))
    # every column changes the image: the same poses without it render otherwise
    for c in ("roll_deg", "fov_deg", "z", "k1"):
        plain = p.assign(**{c: {"roll_deg": 0.0, "fov_deg": 60.0, "z": 1.7, "k1": 0.0}[c]})
        e2, _ = sc.render(CameraPoses.from_table(plain, b.origin))
        changed = [i for i in range(len(p)) if p[c].iloc[i] != plain[c].iloc[i]]
        assert all(not np.array_equal(e2[i], edges[i]) for i in changed), c


def test_rendered_roll_and_fov_are_found_again(aoi, photo_like):
    """A query rendered by ``citygeo render --poses`` with roll r and field of view f scores best, among
    its neighbours in roll (±1, ±2 deg) and fov (±1.5, ±3 deg), at r and f, in both score modes."""
    from render.compare import HypothesisScorer
    from render.scene import CityScene
    from render.store import open_dataset

    root, t = photo_like
    ds = open_dataset(root / "ds")
    p = ds.poses.sort_values("view").reset_index(drop=True)
    b = read_bundle(aoi)
    sc = HypothesisScorer(CityScene(b.mesh()), Camera(*SIZE, 60.0))
    depth = ds.read("depth", p["view"].to_numpy())
    for i in (1, 2, 3):  # rolled, narrow and wide views without distortion
        e, f = ds.read("edges", [p.view[i]])[0], ds.read("faces", [p.view[i]])[0]
        sky = (depth[i] == 65535) & (f == 0)
        pose = p.loc[i, ["x", "y", "yaw_deg", "pitch_deg", "z", "roll_deg", "fov_deg"]].to_numpy(np.float64)
        rr, ff = np.meshgrid(pose[5] + np.array([-2.0, -1.0, 0.0, 1.0, 2.0]),
                             pose[6] + np.array([-3.0, -1.5, 0.0, 1.5, 3.0]), indexing="ij")
        hyp = np.tile(pose, (rr.size, 1))
        hyp[:, 5], hyp[:, 6] = rr.ravel(), ff.ravel()
        views = CameraPoses.from_array(hyp, b.origin)
        for mode in ("lean", "silhouette"):
            q = sc.prepare(e, f, sky=sky, mode=mode)
            s = sc.score(q, views).score.reshape(rr.shape)
            assert np.unravel_index(np.argmax(s), s.shape) == (2, 2), (i, mode, s.round(3))
            assert s[2, 2] == pytest.approx(1.0)


def test_bad_camera_columns_are_one_line_errors(aoi, tmp_path, capsys):
    b = read_bundle(aoi)
    base = free_space_poses(b, 3, seed=2)
    cases = {"roll_deg": (120.0, "roll_deg 120 at row 1 is outside [-90, 90]"),
             "fov_deg": (10.0, "fov_deg 10 at row 1 is outside (10, 120)"),
             "k1": (0.7, "k1 0.7 at row 1 is outside [-0.5, 0.5]")}
    for col, (bad, needle) in cases.items():
        t = base.assign(**{col: {"roll_deg": 0.0, "fov_deg": 60.0, "k1": 0.0}[col]})
        t.loc[1, col] = bad
        path = tmp_path / f"{col}.parquet"
        write_poses(t, b, path)
        fails(capsys, ["render", aoi, "--poses", path, "-o", tmp_path / f"out_{col}", "--quiet"], str(path),
              needle)
        assert not (tmp_path / f"out_{col}").exists()
    t = base.assign(fov_deg=[60.0, np.nan, 60.0])
    write_poses(t, b, tmp_path / "nan.parquet")
    fails(capsys, ["render", aoi, "--poses", tmp_path / "nan.parquet", "-o", tmp_path / "o2", "--quiet"],
          "1 pose(s) have a missing or non-finite fov_deg")
    t = base.assign(roll_deg=["a", "b", "c"])
    pd.DataFrame(t).to_parquet(tmp_path / "text.parquet")
    fails(capsys, ["render", aoi, "--poses", tmp_path / "text.parquet", "-o", tmp_path / "o3", "--quiet"],
          "column roll_deg is not numeric")
    t = base.assign(fov_deg=110.0, k1=-0.3)  # a barrel distortion that folds the corners of a wide view
    write_poses(t, b, tmp_path / "fold.parquet")
    fails(capsys, ["render", aoi, "--poses", tmp_path / "fold.parquet", "-o", tmp_path / "o4", "--quiet"],
          "folds the image corners")
    assert not (tmp_path / "o4").exists()
