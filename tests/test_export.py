"""`citygeo export RUN`: safetensors weights and their config from a run, read without running code."""

from __future__ import annotations

import json
import os
import pickle

import pytest
import torch
from helpers.datasets import make_dataset
from safetensors import safe_open

from citygeo.errors import CityGeoError
from learn import train
from learn.export import export_run, load_exported
from learn.train import TrainConfig
from pipeline.cli import main as cli


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    ds = make_dataset(tmp_path_factory.mktemp("syn") / "ds", pitch=(0.0,), chunk_views=64)
    out = tmp_path_factory.mktemp("runs") / "a"
    train.train_run(TrainConfig(dataset=str(ds), run_dir=str(out), task="A", input="edges+faces", epochs=1,
                           batch_size=32, progress=False, monitor_views=32, arch="resnet18-w0.25"))
    return out


def test_export_writes_safetensors_and_config(run_dir, capsys):
    assert cli(["export", str(run_dir)]) == 0
    assert "model.safetensors" in capsys.readouterr().err
    folder = run_dir / "export"
    cfg = json.loads((folder / "config.json").read_text())
    assert cfg["arch"] == "resnet18-w0.25" and cfg["channels"] == ["edges", "faces"] and cfg["in_channels"] == 2
    assert cfg["labels"]["aoi"]["size"] == [40.0, 40.0] and cfg["epoch"] == 1
    assert cfg["train_config"]["input"] == "edges+faces" and len(cfg["sha256"]) == 64
    with safe_open(str(folder / "model.safetensors"), "pt") as f:
        assert f.metadata()["arch"] == "resnet18-w0.25" and f.metadata()["channels"] == "edges+faces"
        keys = set(f.keys())
    ckpt = torch.load(run_dir / "last.pt", map_location="cpu", weights_only=False)
    assert keys == set(ckpt["model"])


def test_exported_network_computes_what_the_checkpoint_does(run_dir, tmp_path):
    from learn.evaluate import load_model

    export_run(run_dir, tmp_path / "exp")
    model, cfg = load_exported(tmp_path / "exp")
    ref, _ = load_model(run_dir, None, torch.device("cpu"))
    x = torch.rand(3, cfg["in_channels"], *cfg["image_hw"])
    with torch.no_grad():
        assert torch.equal(model(x), ref(x))


class Payload:
    def __reduce__(self):
        return (os.system, (f"touch {self.flag}",))


@pytest.mark.parametrize("how", ["torch.save", "pickle"])
def test_a_malicious_checkpoint_is_refused_and_not_run(tmp_path, capsys, how):
    flag = tmp_path / "pwned"
    Payload.flag = str(flag)
    bad = tmp_path / "evil.pt"
    obj = {"model": {"w": Payload()}, "arch": "resnet18-w0.25"}
    if how == "torch.save":
        torch.save(obj, bad)
    else:
        with open(bad, "wb") as f:
            pickle.dump(obj, f)
    assert cli(["export", str(bad), "-o", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err
    assert err.startswith("citygeo: error: ") and "refused" in err and err.count("\n") == 1
    if how == "torch.save":
        assert "GLOBAL posix.system" in err
    assert not flag.exists() and not (tmp_path / "out").exists()
    pickle.loads(pickle.dumps(Payload()))  # the payload is live: unpickled without the guard, it runs
    assert flag.exists()


def test_foreign_files_are_one_clear_error(tmp_path):
    junk = tmp_path / "junk.pt"
    junk.write_bytes(b"not a checkpoint at all")
    with pytest.raises(CityGeoError, match="refused: not a plain citygeo checkpoint"):
        export_run(junk, tmp_path / "o")
    other = tmp_path / "other.pt"
    torch.save({"weights": torch.zeros(3)}, other)
    with pytest.raises(CityGeoError, match="not a citygeo checkpoint"):
        export_run(other, tmp_path / "o")
    with pytest.raises(CityGeoError, match="no such run folder"):
        export_run(tmp_path / "missing", tmp_path / "o")


def test_exported_files_get_the_umask_mode_and_a_relative_checkpoint(run_dir, tmp_path):
    """model.safetensors and config.json are 0o666 less the umask (not safetensors' private 0600), and the config
    names its checkpoint relative to the export folder, so a run moved with its export still points at it."""
    import shutil

    from citygeo.io import umask

    old = os.umask(0o022)
    try:
        assert umask() == 0o022
        export_run(run_dir, tmp_path / "exp")
        for name in ("model.safetensors", "config.json"):
            assert (tmp_path / "exp" / name).stat().st_mode & 0o777 == 0o644, name
    finally:
        os.umask(old)
    moved = tmp_path / "moved"
    shutil.copytree(run_dir, moved, ignore=shutil.ignore_patterns("export"))
    export_run(moved, moved / "export")
    cfg = json.loads((moved / "export" / "config.json").read_text())
    assert not os.path.isabs(cfg["checkpoint"]) and cfg["checkpoint"].startswith("../")
    assert (moved / "export" / cfg["checkpoint"]).resolve().is_file()
    shutil.move(moved, tmp_path / "elsewhere")
    again = tmp_path / "elsewhere" / "export"
    assert (again / cfg["checkpoint"]).resolve().parent == (tmp_path / "elsewhere").resolve()
    model, _ = load_exported(again)  # the moved export still loads
    assert len(model.state_dict()) == cfg["tensors"]
