"""The study at CPU scale on real data: the embedded Berlin sample through the real AOI and render stages.

A 30 x 30 m AOI with the paper's dense angular grid (yaw every 5 degrees, pitch 0, 3, 6) at a 10 m step,
rendered at 80x60: about 2,300 valid training views and 770 mid-point views. One network trained on the
true poses with the CPU preset (:data:`learn.training_presets.CPU_SMALL`) is evaluated on the training views
(task A) and on the mid-points (task C); one is trained on shuffled poses (task B, the control). Runs by
default: about 3 minutes on 2 idle cores (far longer while other jobs share them).
"""

from __future__ import annotations

import json

import pytest
import torch
from helpers.bundles import BERLIN_CENTER

from learn import evaluate, runtime, train
from learn import training_presets as presets

CENTER = BERLIN_CENTER


@pytest.fixture(scope="module")
def settings():
    # one thread count for the module (it changes float sums): the resumed and the whole run must share it
    return {**presets.CPU_SMALL, "progress": False, "monitor_views": 0, "threads": runtime.auto_threads()}


@pytest.fixture(scope="module")
def berlin(berlin_sample, tmp_path_factory):
    from citygeo.aoi import GridOptions, build_aoi
    from render.run import render_aoi

    root = tmp_path_factory.mktemp("berlin")
    build_aoi([berlin_sample], root / "aoi", center_xy=CENTER, size_m=(30.0, 30.0),
              options=GridOptions(preset="demo", pitch=(0.0, 3.0, 6.0)))
    meta = render_aoi(root / "aoi", root / "ds", image_size_px=(80, 60), progress=False)
    assert meta["valid_views"] > 2000
    return root


@pytest.fixture(scope="module")
def run_a(berlin, settings):
    return train.train_run({**settings, "dataset": str(berlin / "ds"), "run_dir": str(berlin / "A"), "task": "A"})


@pytest.fixture(scope="module")
def metrics_a(run_a):
    return evaluate.evaluate_run(run_a.run_dir)


@pytest.mark.timeout(1200)  # real trainings (the module fixtures train once)
@pytest.mark.slow
def test_task_a_matches_and_c_interpolates(run_a, metrics_a, tmp_path):
    a = metrics_a
    c = evaluate.evaluate_run(run_a.run_dir, split="test")
    base = c["baseline"]
    print("A", json.dumps({k: a[k] for k in ("n", "1nn", "3nn", "xy_err_median_m", "yaw_err_median_deg")}),
          "C", json.dumps({k: c[k] for k in ("n", "D<1_2d", "D<3_2d", "D<1_4d", "D<3_4d", "xy_err_median_m")}),
          "C constant", json.dumps({k: base[k] for k in ("D<1_2d", "D<3_2d", "D<1_4d", "D<3_4d",
                                                         "xy_err_median_m")}))
    assert a["task"] == "A" and a["split"] == "train" and a["1nn"] >= 0.9 and a["3nn"] >= a["1nn"]
    assert a["baseline"]["1nn"] < 0.01
    # task C: far better than answering the mean training pose for every mid-point
    assert c["task"] == "C" and c["split"] == "test" and c["n"] > 500
    assert c["D<1_2d"] >= max(0.2, 3 * base["D<1_2d"]) and c["D<3_4d"] >= 5 * base["D<3_4d"]
    assert c["xy_err_median_m"] < 0.85 * base["xy_err_median_m"]
    # metrics.json is the evaluation just done; each split keeps its own file
    assert json.loads((run_a.run_dir / "metrics.json").read_text())["task"] == "C"
    assert json.loads((run_a.run_dir / "metrics_train.json").read_text())["1nn"] == a["1nn"]
    out = evaluate.make_map(run_a.run_dir, tmp_path / "map.png")
    assert out.stat().st_size > 10_000


@pytest.mark.timeout(1200)  # real trainings (the module fixtures train once)
@pytest.mark.slow
def test_task_b_stays_far_below_a(berlin, settings, metrics_a):
    b = train.train_run({**settings, "dataset": str(berlin / "ds"), "run_dir": str(berlin / "B"), "task": "B"})
    mb = evaluate.evaluate_run(b.run_dir)
    print("B", json.dumps({k: mb[k] for k in ("n", "1nn", "3nn")}), "A", metrics_a["1nn"])
    assert mb["task"] == "B" and mb["1nn"] <= 0.5 * metrics_a["1nn"]


@pytest.mark.timeout(1200)  # real trainings (the module fixtures train once)
@pytest.mark.slow
def test_resumed_run_equals_uninterrupted(berlin, settings):
    kw = {**settings, "dataset": str(berlin / "ds"), "task": "C", "epochs": 2, "image_size": "40x30"}
    whole = train.train_run({**kw, "run_dir": str(berlin / "whole")})
    train.train_run({**kw, "run_dir": str(berlin / "parts"), "stop_after": 1})
    parts = train.train_run({**kw, "run_dir": str(berlin / "parts"), "resume": True})
    assert len(parts.history) == 2
    assert [r["val_loss"] for r in parts.history] == [r["val_loss"] for r in whole.history]
    a = torch.load(berlin / "whole" / "last.pt", weights_only=False)["model"]
    b = torch.load(berlin / "parts" / "last.pt", weights_only=False)["model"]
    assert all(torch.equal(a[k], b[k]) for k in a)
