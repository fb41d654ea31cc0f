"""Checkpoints are data, never code: a pickle with a ``__reduce__`` payload is refused by ``citygeo eval
--checkpoint`` and ``citygeo train --init`` and runs nothing; a damaged dataset is a clear error, never
zeros; an unwritable or full run folder is one error line (issue 13, items 1, 2 and 8)."""

from __future__ import annotations

import errno
import shutil

import numpy as np
import pytest
import torch
from helpers.datasets import make_dataset

from citygeo.errors import CityGeoError
from learn import train
from learn.checkpoint import load_checkpoint_file, plain, save_checkpoint
from pipeline.cli import main as cli

FAST = ["--epochs", "1", "--batch-size", "32", "--arch", "resnet18-w0.25", "--no-progress", "--monitor-views", "16",
        "--threads", "1"]


class _Payload:
    """Unpickling this calls ``exec``: it writes ``marker`` (what a hostile checkpoint would do)."""

    def __init__(self, marker: str) -> None:
        self.marker = marker

    def __reduce__(self):
        return exec, (f"open({self.marker!r}, 'w').write('ran')",)


def evil_checkpoint(path, marker):
    torch.save({"arch": "resnet18-w0.25", "model": {"w": torch.zeros(1)}, "payload": _Payload(str(marker)),
                "channels": ["edges"], "orientation": "quaternion", "epoch": 1}, path)
    return path


def fails(capsys, argv, *needles):
    rc = cli([str(a) for a in argv])
    captured = capsys.readouterr()
    err = captured.err.strip().splitlines()[-1] if captured.err.strip() else ""
    assert rc == 2, (argv, captured.err)
    assert err.startswith("citygeo: error: ") and "Traceback" not in captured.err, captured.err
    for n in needles:
        assert n in err, (n, err)
    return err


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    return make_dataset(tmp_path_factory.mktemp("syn") / "ds", chunk_views=32)


@pytest.fixture(scope="module")
def run(dataset, tmp_path_factory):
    out = tmp_path_factory.mktemp("run") / "r"
    assert cli(["train", str(dataset), "-o", str(out), *FAST]) == 0
    return out


def test_the_payload_is_live(tmp_path):
    """The test file really runs code when unpickled the unsafe way (so the refusals below mean something)."""
    marker = tmp_path / "ran.txt"
    evil_checkpoint(tmp_path / "evil.pt", marker)
    torch.load(tmp_path / "evil.pt", weights_only=False)
    assert marker.read_text() == "ran"


def test_eval_refuses_a_malicious_checkpoint(capsys, run, tmp_path):
    marker = tmp_path / "ran.txt"
    evil = evil_checkpoint(tmp_path / "evil.pt", marker)
    fails(capsys, ["eval", run, "--checkpoint", evil], str(evil), "refused", "nothing in it was run")
    assert not marker.exists()


def test_train_init_refuses_a_malicious_checkpoint(capsys, dataset, tmp_path):
    marker = tmp_path / "ran.txt"
    evil = evil_checkpoint(tmp_path / "evil.pt", marker)
    fails(capsys, ["train", dataset, "-o", tmp_path / "R", "--init", evil, *FAST], str(evil), "refused")
    assert not marker.exists()
    assert not (tmp_path / "R" / "last.pt").exists()


def test_saved_checkpoints_are_plain_data(run):
    ckpt = torch.load(run / "last.pt", map_location="cpu", weights_only=True)  # torch's safe loader, no allowlist
    row = ckpt["history"][-1]
    assert all(type(v) in (int, float, str, bool, type(None)) for v in row.values()), row
    assert isinstance(ckpt["best_val"], float) and ckpt["arch"] == "resnet18-w0.25"


def test_old_checkpoints_with_numpy_history_still_load(tmp_path):
    path = tmp_path / "old.pt"
    torch.save({"arch": "resnet18-w0.25", "model": {"w": torch.ones(2)}, "history": [{"loss": np.float64(0.5)}]},
               path)
    ck = load_checkpoint_file(path)
    assert float(ck["history"][0]["loss"]) == 0.5


def test_foreign_or_garbage_files(tmp_path):
    (tmp_path / "junk.pt").write_bytes(b"\x80\x04not really a pickle" * 10)
    with pytest.raises(CityGeoError, match="junk.pt"):
        load_checkpoint_file(tmp_path / "junk.pt")
    torch.save({"state_dict": {"w": torch.ones(1)}}, tmp_path / "other.pt")
    with pytest.raises(CityGeoError, match="other.pt: not a citygeo checkpoint"):
        load_checkpoint_file(tmp_path / "other.pt")


def test_plain_refuses_objects():
    assert plain({"a": np.float32(1.5), "b": [np.int64(2)], "c": np.arange(2)}) == {"a": 1.5, "b": [2], "c": [0, 1]}
    with pytest.raises(TypeError, match="does not belong"):
        plain({"x": object()})


def test_full_disk_while_saving_is_one_error(tmp_path, monkeypatch):
    def no_space(obj, f, *a, **k):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(torch, "save", no_space)
    with pytest.raises(CityGeoError, match="last.pt: cannot write the checkpoint .No space left"):
        save_checkpoint({"model": {}}, tmp_path / "last.pt")
    assert list(tmp_path.iterdir()) == []  # no temporary file left


def test_train_full_disk_via_cli(capsys, dataset, tmp_path, monkeypatch):
    real = torch.save

    def no_space(obj, f, *a, **k):
        if "last.pt" in str(f):
            raise OSError(errno.ENOSPC, "No space left on device")
        return real(obj, f, *a, **k)

    monkeypatch.setattr(torch, "save", no_space)
    fails(capsys, ["train", dataset, "-o", tmp_path / "R", *FAST], "last.pt", "No space left on device")


def test_train_read_only_output(capsys, dataset, tmp_path, monkeypatch):
    def denied(*a, **k):
        raise PermissionError(errno.EACCES, "Permission denied", str(tmp_path / "ro" / "R"))

    monkeypatch.setattr(train.Path, "mkdir", denied)
    fails(capsys, ["train", dataset, "-o", tmp_path / "ro" / "R", *FAST], "Permission denied", "ro")


# -- 2. damaged datasets -----------------------------------------------------------------------------------
def _chunks(ds):
    return sorted(p for p in (ds / "images.zarr" / "edges" / "c").rglob("*") if p.is_file())


def test_missing_chunk_is_an_error_not_zeros(capsys, dataset, run, tmp_path):
    broken = tmp_path / "ds"
    shutil.copytree(dataset, broken)
    victim = _chunks(broken)[1]
    victim.unlink()
    name = "edges/c/" + "/".join(victim.relative_to(broken / "images.zarr" / "edges" / "c").parts)
    fails(capsys, ["train", broken, "-o", tmp_path / "R", *FAST], "missing", name)
    assert not (tmp_path / "R" / "last.pt").exists()
    fails(capsys, ["eval", run, "--dataset", broken], "missing", name)


def test_corrupt_chunk_is_an_error(capsys, dataset, run, tmp_path):
    broken = tmp_path / "ds"
    shutil.copytree(dataset, broken)
    for victim in _chunks(broken):
        victim.write_bytes(np.random.default_rng(0).bytes(victim.stat().st_size))
    fails(capsys, ["eval", run, "--dataset", broken], "corrupt chunks", "edges/c/")
    fails(capsys, ["sheet", broken, "-o", tmp_path / "s.png", "--n", "4"], "corrupt chunk", "edges/c/")
    assert not (tmp_path / "s.png").exists()
