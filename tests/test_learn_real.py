"""The study at CPU scale on real data: the embedded Berlin sample through the real AOI and render stages.

A 30 x 30 m AOI with the paper's dense angular grid (yaw every 5 degrees, pitch 0, 3, 6) at a 10 m step,
rendered at 80x60: about 2,300 valid training views and 770 mid-point views. One network trained on the
true poses is evaluated on the training views (task A) and on the mid-points (task C); one is trained on
shuffled poses (task B, the control). Runs by default (about two minutes on 2 cores).
"""

from __future__ import annotations

import json

import pytest
import torch

from learn import evaluate, train

CENTER = (391490.0, 5817850.0)
# the CPU preset for small AOIs: the continuous orientation target with its term weighted up, because a
# 10 m step in a 30 m AOI is a far larger label change than a 5 degree yaw step (see learn.labels)
SETTINGS = {"arch": "resnet18-w0.25", "input": "edges+faces", "epochs": 12, "batch_size": 32, "lr": 3e-3,
            "orientation": "circle", "orientation_weight": 3.0, "progress": False, "monitor_views": 0}


@pytest.fixture(scope="module")
def berlin(berlin_sample, tmp_path_factory):
    from citygeo.aoi import build_aoi
    from render.run import main as render

    root = tmp_path_factory.mktemp("berlin")
    build_aoi([berlin_sample], root / "aoi", center_xy=CENTER, size=(30.0, 30.0), preset="demo",
              pitch=(0.0, 3.0, 6.0))
    meta = render(root / "aoi", root / "ds", size=(80, 60), progress=False)
    assert meta["valid_views"] > 2000
    return root


@pytest.fixture(scope="module")
def run_a(berlin):
    return train.main({**SETTINGS, "dataset": str(berlin / "ds"), "run_dir": str(berlin / "A"), "task": "A"})


@pytest.mark.slow
def test_task_a_matches_and_c_interpolates(run_a, berlin, tmp_path):
    a = evaluate.main(run_a.run_dir)
    c = evaluate.main(run_a.run_dir, split="test")
    print("A", json.dumps({k: a[k] for k in ("n", "1nn", "3nn")}),
          "C", json.dumps({k: c[k] for k in ("n", "D<1_2d", "D<3_2d", "D<1_4d", "D<3_4d", "xy_err_median_m")}),
          "C constant", json.dumps({k: c["baseline"][k] for k in ("D<1_2d", "D<3_2d", "D<1_4d", "D<3_4d")}))
    assert a["task"] == "A" and a["1nn"] >= 0.9
    assert c["task"] == "C"
    base = c["baseline"]
    assert c["D<1_2d"] >= 2 * base["D<1_2d"] and c["D<3_4d"] >= 3 * base["D<3_4d"]
    assert c["xy_err_median_m"] < 0.5 * base["xy_err_median_m"]
    out = evaluate.make_map(run_a.run_dir, tmp_path / "map.png")
    assert out.stat().st_size > 10_000


@pytest.mark.slow
def test_task_b_stays_far_below_a(run_a, berlin):
    b = train.main({**SETTINGS, "dataset": str(berlin / "ds"), "run_dir": str(berlin / "B"), "task": "B"})
    mb = evaluate.main(b.run_dir)
    ma = json.loads((run_a.run_dir / "metrics_train.json").read_text()) if (
        run_a.run_dir / "metrics_train.json").is_file() else evaluate.main(run_a.run_dir)
    print("B", json.dumps({k: mb[k] for k in ("n", "1nn", "3nn")}))
    assert mb["task"] == "B" and mb["1nn"] <= 0.5 * ma["1nn"]


@pytest.mark.slow
def test_resumed_run_equals_uninterrupted(berlin):
    kw = {**SETTINGS, "dataset": str(berlin / "ds"), "task": "C", "epochs": 2}
    whole = train.main({**kw, "run_dir": str(berlin / "whole")})
    train.main({**kw, "run_dir": str(berlin / "parts"), "stop_after": 1})
    parts = train.main({**kw, "run_dir": str(berlin / "parts"), "resume": True})
    assert [r["val_loss"] for r in parts.history] == [r["val_loss"] for r in whole.history]
    a = torch.load(berlin / "whole" / "last.pt", weights_only=False)["model"]
    b = torch.load(berlin / "parts" / "last.pt", weights_only=False)["model"]
    assert all(torch.equal(a[k], b[k]) for k in a)
