"""Training presets: `citygeo train --preset`, flags over presets, the device-aware default, config.json."""

from __future__ import annotations

import argparse
import json

import pytest
import torch
from helpers.datasets import make_dataset

from learn import training_presets as presets
from learn.cli import add_train_arguments, run_train, train_config
from learn.models import build_model, count_parameters
from pipeline.cli import main as citygeo_cli


def parse(*argv: str) -> dict:
    p = add_train_arguments(argparse.ArgumentParser())
    return train_config(p.parse_args(["DS", "-o", "RUN", *argv]))


@pytest.fixture
def no_cuda(monkeypatch):
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)


def test_cpu_default_is_the_tuned_preset(no_cuda):
    cfg = parse("--task", "A", "--input", "edges+faces", "--arch", "resnet18-w0.25", "--epochs", "20")
    assert cfg["preset"] == presets.CPU_DEFAULT == "cpu-demo"
    for k in ("lr", "batch_size", "orientation", "orientation_weight", "schedule"):
        assert cfg[k] == presets.CPU_DEMO[k], k
    assert (cfg["lr"], cfg["batch_size"], cfg["orientation"], cfg["orientation_weight"]) == (6e-3, 32, "circle", 3.0)
    assert cfg["input"] == "edges+faces" and cfg["epochs"] == 20


def test_cuda_default_is_paper(monkeypatch):
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    cfg = parse()
    assert cfg["preset"] == "paper" and cfg["arch"] == "resnet50-c4" and cfg["orientation"] == "quaternion"
    assert cfg["orientation_weight"] == 1.0 and cfg["loss"] == "l2"
    assert parse("--device", "cuda:0")["preset"] == "paper"  # named CUDA: no need to look
    assert parse("--device", "cpu")["preset"] == "cpu-demo"


def test_explicit_flags_always_win(no_cuda):
    """A flag equal to a built-in default still overrides the preset (argparse defaults are None)."""
    cfg = parse("--preset", "cpu-small", "--batch-size", "64", "--lr", "2e-3", "--orientation", "quaternion",
                "--orientation-weight", "1")
    assert cfg["preset"] == "cpu-small" and cfg["epochs"] == presets.CPU_SMALL["epochs"] == 30
    assert (cfg["batch_size"], cfg["lr"], cfg["orientation"], cfg["orientation_weight"]) == (64, 2e-3, "quaternion",
                                                                                           1.0)
    paper = parse("--preset", "paper", "--arch", "resnet50", "--epochs", "3")
    assert paper["arch"] == "resnet50" and paper["epochs"] == 3 and paper["batch_size"] == 64
    assert parse("--preset", "cpu-small")["input"] == "edges"  # a preset never picks the input type
    plain = parse("--preset", "none")  # the built-in defaults, as train_run without settings
    assert (plain["lr"], plain["batch_size"], plain["orientation"], plain["epochs"]) == (2e-3, 64, "quaternion", 20)
    exp = parse("--preset", "cpu-experiments")  # nor the task, the device or the progress display
    assert exp["task"] == "A" and exp["device"] == "auto" and exp["epochs"] == 12
    assert parse("--preset", "cpu-experiments", "--task", "c")["task"] == "C"
    # a key only other presets hold gets the built-in default
    assert parse("--preset", "paper")["optimizer"] == "adamw" and parse("--preset", "cpu-demo")["image_size"] is None


def test_unknown_preset_is_a_clear_error(capsys):
    assert citygeo_cli(["train", "DS", "-o", "RUN", "--preset", "nope"]) == 2  # argparse's error: one line
    err = capsys.readouterr().err
    assert "--preset" in err and "Traceback" not in err


def test_paper_preset_is_the_papers_network():
    assert presets.GPU_TRAIN["arch"] == presets.training_preset("paper")["arch"] == "resnet50-c4"
    assert presets.training_preset("gpu") == presets.training_preset("paper")
    assert abs(count_parameters(build_model(presets.GPU_TRAIN["arch"], 3)) - 8.5e6) <= 0.1e6


def test_config_json_records_the_preset(tmp_path, no_cuda):
    ds = make_dataset(tmp_path / "ds", chunk_views=64)
    p = add_train_arguments(argparse.ArgumentParser())
    args = p.parse_args([str(ds), "-o", str(tmp_path / "run"), "--preset", "cpu-small", "--epochs", "1",
                         "-q", "--monitor-views", "16", "--threads", "1"])
    assert run_train(args) == 0
    conf = json.loads((tmp_path / "run" / "config.json").read_text())
    assert conf["preset"] == "cpu-small" and conf["epochs"] == 1 and conf["lr"] == presets.CPU_SMALL["lr"]
    assert conf["orientation"] == "circle" and conf["batch_size"] == 32


def test_one_resolver_in_one_order(no_cuda):
    """learn.settings.resolve_training: defaults < one preset (named, else the device's) < config < flags."""
    from learn.settings import resolve_training

    assert resolve_training()["preset"] == "cpu-demo" and resolve_training({"device": "cuda"})["preset"] == "paper"
    s = resolve_training({"preset": "cpu-small", "epochs": 3, "lr": 1e-3}, {"epochs": 5, "lr": None})
    assert s["epochs"] == 5 and s["lr"] == 1e-3 and s["batch_size"] == presets.CPU_SMALL["batch_size"]
    assert "image_size" not in s  # a named preset replaces the device's: nothing of cpu-demo's (nor cpu's)
    assert "input" not in s  # a preset never picks the input type
    assert resolve_training({"preset": "cpu"})["image_size"] == "80x60"
    assert resolve_training({"preset": "cpu", "image_size": None})["image_size"] is None  # a config's None counts
    assert resolve_training(flags={"preset": "cpu", "image_size": None})["image_size"] == "80x60"  # a flag's not
    assert resolve_training({"preset": "cpu"}, {"preset": "paper"})["arch"] == "resnet50-c4"  # flags name first
    assert resolve_training(preset="cpu-experiments")["epochs"] == presets.CPU_EXPERIMENTS["epochs"]
    assert resolve_training({"preset": "cpu-small"}, preset="cpu-experiments")["preset"] == "cpu-small"
    assert resolve_training({"preset": "none"}) == {"preset": "none"}


def test_the_demo_trains_with_the_cpu_preset_whole(no_cuda):
    """The demo's training is the ``cpu`` preset as measured (docs/training-presets.md), with no setting of its
    own laid over it; ``--epochs`` alone changes the epochs."""
    from pipeline.demo import demo_config
    from pipeline.study.runner import train_settings

    settings = train_settings(demo_config())
    assert settings["preset"] == "cpu"
    for k, v in presets.CPU_TRAIN.items():
        assert settings[k] == v, k
    assert (settings["batch_size"], settings["lr"], settings["epochs"]) == (64, 8e-3, 15)
    short = train_settings(demo_config(epochs=3))
    assert short["epochs"] == 3 and short["batch_size"] == settings["batch_size"] and short["lr"] == settings["lr"]


@pytest.mark.parametrize("name, epochs", [("cpu_table1", 12), ("citywide", 2)])
def test_studies_on_the_cpu_preset_keep_the_settings_they_were_measured_with(name, epochs):
    """configs/cpu_table1.toml and configs/citywide.toml name the ``cpu`` preset but pin the batch and rate their
    figures were measured with (batch 32, lr 3e-3), so moving the demo's preset does not change those studies."""
    import tomllib
    from pathlib import Path

    from pipeline.study.runner import parse_config, train_settings

    path = Path(__file__).resolve().parents[1] / "configs" / f"{name}.toml"
    settings = train_settings(parse_config(tomllib.loads(path.read_text()), path.parent, check_files=False))
    assert settings["preset"] == "cpu"
    assert (settings["batch_size"], settings["lr"], settings["epochs"]) == (32, 3e-3, epochs)
    assert settings["batch_size"] != presets.CPU_TRAIN["batch_size"]
