"""Training, resuming, transfer, evaluation and maps on a small synthetic dataset (seconds each)."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pandas as pd
import pytest
import torch
from helpers.datasets import make_dataset

from citygeo.errors import CityGeoError
from learn import evaluate, runtime, train
from learn.train import TrainConfig

# one thread count for the whole module (it changes float sums): runs compared bit for bit must share it
THREADS = runtime.auto_threads()
FAST = {"epochs": 3, "batch_size": 32, "lr": 3e-3, "progress": False, "monitor_views": 64, "arch": "resnet18-w0.25",
        "threads": THREADS}
METRIC_KEYS = ("task", "split", "n", "1nn", "3nn", "D<1_2d", "D<3_2d", "D<1_4d", "D<3_4d", "xy_err_mean_m",
               "xy_err_median_m", "yaw_err_mean_deg", "yaw_err_median_deg", "pitch_err_mean_deg",
               "pitch_err_median_deg", "inference_ms_per_image")
PRED_COLS = ("view", "split", "x", "y", "yaw_deg", "pitch_deg", "pred_x", "pred_y", "pred_yaw_deg",
             "pred_pitch_deg")


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    return make_dataset(tmp_path_factory.mktemp("syn") / "ds", chunk_views=64)


def cfg(dataset, run_dir, **kw):
    return TrainConfig(dataset=str(dataset), run_dir=str(run_dir), **{**FAST, **kw})


def weights(run_dir, name="last.pt"):
    return torch.load(run_dir / name, map_location="cpu", weights_only=False)["model"]


def same_weights(a, b):
    return all(torch.equal(a[k], b[k]) for k in a)


@pytest.fixture(scope="module")
def run_a(dataset, tmp_path_factory):
    run_dir = tmp_path_factory.mktemp("runs") / "a"
    return train.train_run(cfg(dataset, run_dir, task="A", input="edges+faces"))


def test_run_folder(run_a):
    d = run_a.run_dir
    for f in ("config.json", "views.parquet", "last.pt", "best.pt", "metrics.jsonl", "curves.png"):
        assert (d / f).is_file(), f
    conf = json.loads((d / "config.json").read_text())
    assert conf["task"] == "A" and conf["channels"] == ["edges", "faces"] and conf["select_resolved"] == "last"
    assert conf["split_seed"] == 0 and conf["label_seed"] == 0 and conf["aoi"]["grid"]["step"] == 10.0
    rows = [json.loads(line) for line in (d / "metrics.jsonl").read_text().splitlines()]
    assert [r["epoch"] for r in rows] == [1, 2, 3]
    assert {"train_loss", "val_loss", "fit_1nn", "val_1nn", "test_D<1_2d", "images_per_s"} <= set(rows[-1])
    assert rows[-1]["train_loss"] < rows[0]["train_loss"]
    views = pd.read_parquet(d / "views.parquet")
    assert set(views["role"]) == {"fit", "val"} and (views["role"] == "val").mean() == pytest.approx(0.1, abs=0.01)
    assert (views["label_pose"] == views["pose"]).all()
    assert run_a.finished and run_a.checkpoint.name == "last.pt"


def test_same_seed_same_numbers(run_a, dataset, tmp_path):
    again = train.train_run(cfg(dataset, tmp_path / "again", task="A", input="edges+faces"))
    assert [r["train_loss"] for r in again.history] == [r["train_loss"] for r in run_a.history]
    assert [r["val_loss"] for r in again.history] == [r["val_loss"] for r in run_a.history]
    assert same_weights(weights(again.run_dir), weights(run_a.run_dir))


def test_resume_equals_uninterrupted(run_a, dataset, tmp_path):
    d = tmp_path / "killed"
    part = train.train_run(cfg(dataset, d, task="A", input="edges+faces", stop_after=1))
    assert part.epochs_done == 1 and not part.finished
    with pytest.raises(CityGeoError, match="--resume"):
        train.train_run(cfg(dataset, d, task="A", input="edges+faces"))
    with pytest.raises(CityGeoError, match="settings differ.*lr"):
        train.train_run(cfg(dataset, d, task="A", input="edges+faces", resume=True, lr=1e-3))
    (d / ".last.pt.partial").write_bytes(b"junk from a kill during a save")  # never read
    done = train.train_run(cfg(dataset, d, task="A", input="edges+faces", resume=True))
    assert done.epochs_done == 3
    assert [r["train_loss"] for r in done.history] == [r["train_loss"] for r in run_a.history]
    assert same_weights(weights(d), weights(run_a.run_dir))
    assert len((d / "metrics.jsonl").read_text().splitlines()) == 3
    # resuming a finished run does nothing more
    assert train.train_run(cfg(dataset, d, task="A", input="edges+faces", resume=True)).epochs_done == 3


def test_threads_resolved_recorded_and_kept_on_resume(dataset, tmp_path):
    assert 1 <= runtime.auto_threads() <= runtime.cpu_cores()
    kw = {**FAST, "threads": None, "epochs": 2, "input": "edges", "image_size": "32x24", "monitor_views": 0}
    d = tmp_path / "t"
    torch.set_num_threads(2)
    train.train_run(cfg(dataset, d, **{**kw, "threads": 1}, stop_after=1))
    assert torch.get_num_threads() == 2  # the stage put the caller's count back
    assert json.loads((d / "config.json").read_text())["threads"] == 1
    train.train_run(cfg(dataset, d, **kw, resume=True))  # no --threads: the run's own count, whatever the load
    assert json.loads((d / "config.json").read_text())["threads"] == 1
    fresh = train.train_run(cfg(dataset, tmp_path / "f", **{**kw, "epochs": 1}))
    assert 1 <= json.loads((fresh.run_dir / "config.json").read_text())["threads"] <= runtime.cpu_cores()


def test_eval_task_a_and_c_of_one_run(run_a):
    m = evaluate.evaluate_run(run_a.run_dir)
    assert set(METRIC_KEYS) <= set(m)
    assert m["task"] == "A" and m["split"] == "train" and m["1nn"] is not None
    # the headline is over the fitted views; the validation views apart (by_role), and all of them too
    br = m["by_role"]
    assert set(br) == {"fit", "val", "all"} and br["fit"]["n"] + br["val"]["n"] == br["all"]["n"]
    assert m["headline_views"] == "fit" and m["n"] == br["fit"]["n"] and m["1nn"] == br["fit"]["1nn"]
    assert m["3nn"] == br["fit"]["3nn"] and m["baseline"]["n"] == m["n"]
    assert m["baseline"]["1nn"] < 0.05
    c = evaluate.evaluate_run(run_a.run_dir, split="test")
    assert c["task"] == "C" and c["split"] == "test" and c["1nn"] is None and c["D<1_2d"] is not None
    d = run_a.run_dir
    assert json.loads((d / "metrics.json").read_text()) == json.loads((d / "metrics_test.json").read_text())
    assert (d / "metrics_train.json").is_file() and (d / "metrics_test.json").is_file()
    pred = pd.read_parquet(d / "predictions.parquet")
    assert set(PRED_COLS) <= set(pred.columns)
    assert pred["split"].value_counts().to_dict() == {"train": br["all"]["n"], "test": c["n"]}
    assert c["headline_views"] == "test" and "by_role" not in c
    # the true columns are the views' poses, predictions are in the model CRS, yaw in [0, 360)
    tr = pred[pred["split"] == "train"]
    assert tr["x"].min() >= 1000 and tr["pred_yaw_deg"].between(0, 360).all()
    assert float(tr.loc[tr["role"] == "fit", "nn1"].mean()) == pytest.approx(m["1nn"])
    assert float(tr.loc[tr["role"] == "val", "nn1"].mean()) == pytest.approx(br["val"]["1nn"])
    assert float(tr["nn1"].mean()) == pytest.approx(br["all"]["1nn"])
    evaluate.evaluate_run(d, split="test")  # re-evaluating a split replaces its rows
    assert len(pd.read_parquet(d / "predictions.parquet")) == len(pred)


def test_map_png(run_a, tmp_path):
    out = evaluate.make_map(run_a.run_dir, tmp_path / "map.png")
    assert out.is_file() and out.stat().st_size > 10_000
    out = evaluate.make_map(run_a.run_dir, tmp_path / "map_c.png", split="test")
    assert out.is_file()


def test_task_b_shuffled_labels_recorded(dataset, tmp_path):
    r = train.train_run(cfg(dataset, tmp_path / "b", task="B", input="edges", epochs=1, label_seed=5))
    views = pd.read_parquet(r.run_dir / "views.parquet")
    assert (views["label_pose"] != views["pose"]).mean() > 0.9
    assert sorted(views["label_pose"]) == sorted(views["pose"])
    r2 = train.train_run(cfg(dataset, tmp_path / "b2", task="B", input="edges", epochs=1, label_seed=5))
    assert pd.read_parquet(r2.run_dir / "views.parquet").equals(views)
    m = evaluate.evaluate_run(r.run_dir)
    assert m["task"] == "B" and m["split"] == "train"
    pred = pd.read_parquet(r.run_dir / "predictions.parquet")
    # the true columns hold the shuffled label the network was trained on
    poses = pd.read_parquet(dataset / "poses.parquet").set_index("pose")
    lab = poses.loc[pred["label_pose"].to_numpy()]
    assert np.allclose(pred["x"], lab["x"]) and np.allclose(pred["yaw_deg"], lab["yaw_deg"])
    assert not np.allclose(pred["x"], poses.loc[pred["pose"].to_numpy(), "x"])


def test_task_c_selects_best_epoch_and_circle_target(dataset, tmp_path):
    r = train.train_run(cfg(dataset, tmp_path / "c", task="C", input="faces", orientation="circle", epochs=2,
                       image_size="32x24", schedule="cosine"))
    conf = json.loads((r.run_dir / "config.json").read_text())
    assert conf["select_resolved"] == "best" and conf["image_hw"] == [24, 32]
    assert r.checkpoint.name == "best.pt"
    m = evaluate.evaluate_run(r.run_dir)
    assert m["task"] == "C" and m["split"] == "test" and m["orientation"] == "circle"
    assert m["checkpoint"] == "best.pt" and m["checkpoint_epoch"] == r.best_epoch


def test_transfer_init(run_a, dataset, tmp_path):
    r = train.train_run(cfg(dataset, tmp_path / "t", task="A", input="edges+faces", epochs=1, init=str(run_a.run_dir)))
    conf = json.loads((r.run_dir / "config.json").read_text())
    assert conf["init_from"].endswith("last.pt")
    assert r.history[0]["train_loss"] < run_a.history[0]["train_loss"]  # starts from learned weights
    with pytest.raises(CityGeoError, match="architecture is resnet18-w0.25"):
        train.train_run(cfg(dataset, tmp_path / "t2", input="edges+faces", arch="resnet34-w0.25",
                       init=str(run_a.run_dir)))
    with pytest.raises(CityGeoError, match="trained on input 'edges\\+faces'"):
        train.train_run(cfg(dataset, tmp_path / "t3", input="edges+depth", init=str(run_a.run_dir / "best.pt")))
    with pytest.raises(CityGeoError, match="orientation target"):
        train.train_run(cfg(dataset, tmp_path / "t4", input="edges+faces", orientation="circle",
                       init=str(run_a.run_dir)))
    with pytest.raises(CityGeoError, match="no such checkpoint"):
        train.train_run(cfg(dataset, tmp_path / "t5", input="edges+faces", init=str(tmp_path / "nope.pt")))


def test_train_flags():
    import argparse

    from learn.cli import add_train_arguments, train_config

    args = add_train_arguments(argparse.ArgumentParser()).parse_args(
        ["ds", "-o", "run", "--task", "C", "--input", "edges+faces", "--arch", "resnet34-w0.5", "--epochs", "7",
         "--batch-size", "16", "--lr", "0.01", "--device", "cpu", "--init", "other/best.pt", "--seed", "3",
         "--resume", "--orientation", "circle"])
    c = TrainConfig.from_dict(train_config(args))
    assert (c.task, c.input, c.arch, c.epochs, c.batch_size, c.lr, c.device, c.init, c.seed, c.resume,
            c.orientation) == ("C", "edges+faces", "resnet34-w0.5", 7, 16, 0.01, "cpu", "other/best.pt", 3, True,
                               "circle")


def test_train_options_are_the_config_fields():
    """Every TrainConfig field is a `citygeo train` option with the dataclass's default, and old spellings parse."""
    import argparse
    from dataclasses import fields

    from learn.cli import add_train_arguments, train_config

    parser = add_train_arguments(argparse.ArgumentParser())
    dests = {a.dest for a in parser._actions}
    missing = {f.name for f in fields(TrainConfig)} - dests - {"progress"}  # progress is -q/--quiet
    assert not missing, missing
    defaults = TrainConfig.from_dict(train_config(parser.parse_args(["ds", "-o", "run", "--preset", "none"])))
    assert defaults == TrainConfig(dataset="ds", run_dir="run", preset="none")
    from learn import training_presets

    auto = train_config(parser.parse_args(["ds", "-o", "run"]))  # no --preset: the device's (issue 14)
    name = training_presets.default_for("auto")
    assert auto["preset"] == name and auto["lr"] == training_presets.training_preset(name)["lr"]
    old = train_config(parser.parse_args(["ds", "--run-dir", "run", "--no-progress"]))
    assert old["run_dir"] == "run" and old["progress"] is False
    assert train_config(parser.parse_args(["ds", "-o", "run", "-q"]))["progress"] is False


def test_bad_input(dataset, tmp_path):
    empty = make_dataset(tmp_path / "empty", all_invalid=True, invalid_every=0)
    with pytest.raises(CityGeoError, match="no valid training views"):
        train.train_run(cfg(empty, tmp_path / "r1"))
    nodepth = make_dataset(tmp_path / "nodepth", drop_channels=("depth",), invalid_every=0)
    with pytest.raises(CityGeoError, match="needs 'depth' images"):
        train.train_run(cfg(nodepth, tmp_path / "r2", input="edges+faces+depth"))
    if not torch.cuda.is_available():
        with pytest.raises(CityGeoError, match="CUDA is not available"):
            train.train_run(cfg(dataset, tmp_path / "r3", device="cuda"))
    with pytest.raises(CityGeoError, match="unknown task"):
        train.train_run(cfg(dataset, tmp_path / "r4", task="D"))
    with pytest.raises(CityGeoError, match="no such dataset"):
        train.train_run(cfg(tmp_path / "missing", tmp_path / "r5"))
    with pytest.raises(CityGeoError, match="not a training run"):
        evaluate.evaluate_run(tmp_path / "r5")


def test_cli_is_import_light_and_runs(dataset, tmp_path):
    code = "import sys, learn.cli; assert 'torch' not in sys.modules, 'torch imported'"
    subprocess.run([sys.executable, "-c", code], check=True)
    run_dir = tmp_path / "cli"
    p = subprocess.run([sys.executable, "-m", "learn", str(dataset), "-o", str(run_dir), "--input", "edges",
                        "--epochs", "1", "--arch", "resnet18-w0.25", "--no-progress", "--monitor-views", "16",
                        "--device", "cpu", "--eval"], capture_output=True, text=True)
    assert p.returncode == 0, p.stderr
    assert "1/1 epochs" in p.stderr and "1nn" in p.stderr and p.stdout == ""
    assert json.loads((run_dir / "metrics.json").read_text())["task"] == "A"
    # citygeo eval --split test on a task-A run: task C figures, in metrics.json and metrics_test.json
    p = subprocess.run([sys.executable, "-m", "pipeline", "eval", str(run_dir), "--split", "test", "--json",
                        "--device", "cpu"], capture_output=True, text=True)
    assert p.returncode == 0, p.stderr
    m = json.loads((run_dir / "metrics.json").read_text())
    assert m["task"] == "C" and m["split"] == "test" and set(METRIC_KEYS) <= set(m)
    assert json.loads(p.stdout[p.stdout.index("{"):])["n"] == m["n"]
    assert json.loads((run_dir / "metrics_test.json").read_text()) == m
    assert json.loads((run_dir / "metrics_train.json").read_text())["task"] == "A"
    assert set(PRED_COLS) <= set(pd.read_parquet(run_dir / "predictions.parquet").columns)
    p = subprocess.run([sys.executable, "-m", "pipeline", "map", str(run_dir), "-o", str(tmp_path / "m.png"),
                        "--device", "cpu"], capture_output=True, text=True)
    assert p.returncode == 0, p.stderr
    assert (tmp_path / "m.png").stat().st_size > 10_000
    p = subprocess.run([sys.executable, "-m", "pipeline", "eval", str(tmp_path / "nope")],
                       capture_output=True, text=True)
    assert p.returncode == 2 and "not a training run" in p.stderr and "Traceback" not in p.stderr
    p = subprocess.run([sys.executable, "-m", "learn.train", str(dataset), "-o", str(tmp_path / "x"),
                        "--input", "rgb"], capture_output=True, text=True)
    assert p.returncode == 2 and "unknown input type 'rgb'" in p.stderr and "Traceback" not in p.stderr


def test_presets_are_valid_settings():
    from learn import training_presets as presets

    for name in presets.TRAINING_PRESETS:
        p = presets.training_preset(name)
        TrainConfig.from_dict({**p, "dataset": "d", "run_dir": "r"})  # every key a training setting
        p["epochs"] = -1
        assert presets.training_preset(name)["epochs"] > 0  # a copy
    with pytest.raises(CityGeoError, match="unknown training preset"):
        presets.training_preset("gpu-huge")
