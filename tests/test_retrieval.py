"""The retrieval baseline on a small real render of the embedded Berlin sample (40x30 images)."""

from __future__ import annotations

import json

import numpy as np
import pytest
from helpers.bundles import BERLIN_CENTER

from citygeo.errors import CityGeoError
from learn import retrieval

CENTER = BERLIN_CENTER


@pytest.fixture(scope="module")
def ds(berlin_sample, tmp_path_factory):
    from citygeo.aoi import GridOptions, build_aoi
    from render.run import render_aoi

    root = tmp_path_factory.mktemp("retrieval")
    build_aoi([berlin_sample], root / "aoi", center_xy=CENTER, size_m=(30.0, 30.0),
              options=GridOptions(preset="demo", yaw_step=15.0, pitch=(0.0, 3.0, 6.0)))
    meta = render_aoi(root / "aoi", root / "ds", image_size_px=(40, 30), progress=False)
    assert meta["valid_views"] > 700
    return root / "ds"


def test_task_a_exact_and_leave_one_out(ds, tmp_path):
    r = retrieval.retrieval_run(ds, tmp_path, split="train", k=4)
    assert r["task"] == "A" and r["n"] == r["n_db"] > 700
    assert r["dims"] == 2 * 20 * 15 and r["dtype"] == "float16" and r["model_bytes"] == 0
    # the database holds every query: exact retrieval finds the view itself
    assert r["nearest"]["1nn"] == 1.0 and r["nearest"]["xy_err_mean_m"] == 0.0
    loo = r["leave_one_out"]
    # without its own view a query answers another grid pose: 1nn is impossible, the pose is still close
    assert loo["nearest"]["1nn"] == 0.0
    assert loo["interpolated"]["1nn"] > 0.0
    assert loo["nearest"]["D<3_2d"] > 0.8 and loo["nearest"]["xy_err_median_m"] <= 15.0
    for key in ("query_ms_per_image", "descriptor_ms_per_image", "search_ms_per_image", "build_s", "db_bytes"):
        assert r[key] > 0
    assert r["db_bytes"] >= r["n_db"] * r["dims"] * 2
    saved = json.loads((tmp_path / "retrieval_train.json").read_text())
    assert saved["nearest"] == r["nearest"] and not list(tmp_path.glob(".*"))


def test_task_c_interpolation_beats_nearest(ds, tmp_path):
    r = retrieval.retrieval_run(ds, tmp_path, split="test", k=4)
    assert r["task"] == "C" and "leave_one_out" not in r
    near, interp = r["nearest"], r["interpolated"]
    assert near["1nn"] is None and near["n"] == r["n"] > 200
    assert interp["D<1_2d"] > near["D<1_2d"] and interp["xy_err_median_m"] < near["xy_err_median_m"]
    # far better than chance: a random training position shares the mid-point's 2D cell 1 time in 9 here
    assert near["D<3_2d"] > 0.7
    md = retrieval.retrieval_markdown(r, regressor={**near, "arch": "resnet18-w0.25", "input": "edges+faces",
                                                    "inference_ms_per_image": 1.5})
    assert "| D<1_2d |" in md and "regressor (resnet18-w0.25)" in md and "1nn" not in md.split("|---")[1]


def test_learned_descriptor(ds, tmp_path):
    from learn import train

    run = train.train_run({"dataset": str(ds), "run_dir": str(tmp_path / "run"), "input": "edges+faces",
                      "arch": "resnet18-w0.125", "epochs": 1, "batch_size": 32, "progress": False,
                      "monitor_views": 0, "threads": 1})
    r = retrieval.retrieval_run(ds, None, split="test", descriptor="learned", run_dir=run.run_dir)
    assert r["dims"] == 64 and r["nearest"]["n"] > 200 and r["query_ms_per_image"] > 0
    assert r["model_bytes"] > 4 * 100_000 and " model |" in retrieval.retrieval_markdown(r)
    with pytest.raises(CityGeoError, match="needs a trained run"):
        retrieval.retrieval_run(ds, None, descriptor="learned")
    with pytest.raises(CityGeoError, match="not edges"):
        retrieval.retrieval_run(ds, None, input="edges", descriptor="learned", run_dir=run.run_dir)


def test_blocked_search_equals_one_block(monkeypatch):
    rng = np.random.default_rng(0)
    db = retrieval.normalize(rng.normal(size=(3000, 24)).astype(np.float32), np.zeros((1, 24), np.float32))
    whole = retrieval.search(db[:200], db, 5, exclude=np.arange(200))
    monkeypatch.setattr(retrieval, "DB_BLOCK", 700)
    monkeypatch.setattr(retrieval, "SEARCH_BLOCK", 64)
    blocked = retrieval.search(db[:200], db, 5, exclude=np.arange(200))
    assert np.array_equal(whole[1], blocked[1]) and np.allclose(whole[0], blocked[0])
    assert (whole[1][:, 0] != np.arange(200)).all()


def test_search_and_interpolate_units():
    db = retrieval.normalize(np.eye(4, dtype=np.float32)[[0, 1, 2, 3, 0]], np.zeros((1, 4), np.float32))
    sims, rows = retrieval.search(db[:2], db, k=2)
    assert set(rows[0]) == {0, 4} and rows[1, 0] == 1
    _, rows = retrieval.search(db[:1], db, k=1, exclude=np.array([0]))
    assert rows[0, 0] == 4
    poses = {"x": np.array([0.0, 10.0]), "y": np.array([0.0, 0.0]), "yaw_deg": np.array([350.0, 10.0]),
             "pitch_deg": np.array([0.0, 6.0])}
    p = retrieval.interpolate(poses, np.array([[0.5, 0.5]]), np.array([[0, 1]]))
    assert p["x"][0] == pytest.approx(5.0) and p["pitch_deg"][0] == pytest.approx(3.0)
    assert min(p["yaw_deg"][0], 360 - p["yaw_deg"][0]) == pytest.approx(0.0, abs=1e-9)  # circular mean
    with pytest.raises(CityGeoError, match="descriptor"):
        retrieval.retrieval_run("nowhere", None, descriptor="sift")
