"""Training with DistributedDataParallel: ``torchrun --nproc-per-node 2`` (gloo) follows the one-process run."""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from helpers.datasets import make_dataset

from citygeo.io import MARKER
from learn import ddp, evaluate, train
from learn.cli import add_train_arguments, train_config
from learn.ddp import Dist

ROOT = Path(__file__).resolve().parents[1]
ARGS = {"arch": "resnet18-w0.125", "epochs": 2, "batch_size": 32, "lr": 2e-3, "monitor_views": 32,
        "progress": False, "seed": 0, "device": "cpu"}


def _env() -> dict[str, str]:
    env = dict(os.environ, OMP_NUM_THREADS="1", CITYGEO_DDP_BACKEND="gloo")
    env["PYTHONPATH"] = os.pathsep.join([str(ROOT), env.get("PYTHONPATH", "")])
    return env


def _torchrun() -> list[str]:
    exe = Path(sys.executable).with_name("torchrun")
    return [str(exe)] if exe.is_file() else [sys.executable, "-m", "torch.distributed.run"]


def _history(run_dir: Path) -> list[dict]:
    return [json.loads(line) for line in (run_dir / "metrics.jsonl").read_text().splitlines()]


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    root = tmp_path_factory.mktemp("ddp")
    ds = make_dataset(root / "ds", width=32, height=24, chunk_views=64)
    one = train.train_run({**ARGS, "dataset": str(ds), "run_dir": str(root / "one"), "threads": 1})
    cmd = [*_torchrun(), "--standalone", "--nproc-per-node", "2", "-m", "learn",
           *ddp.train_argv({**ARGS, "dataset": str(ds), "run_dir": str(root / "two")})]
    p = subprocess.run(cmd, env=_env(), capture_output=True, text=True, timeout=150)
    assert p.returncode == 0, p.stderr[-4000:]
    return ds, one, root / "two", p.stderr


def test_two_ranks_follow_the_one_process_loss_curve(runs):
    _, one, two, log = runs
    h1, h2 = one.history, _history(two)
    assert [r["epoch"] for r in h2] == [1, 2]
    assert h2[-1]["train_loss"] < h2[0]["train_loss"]
    for a, b in zip(h1, h2, strict=True):
        # the same global batches; on the CPU batch norm sees each rank's half, hence the tolerance
        assert b["train_loss"] == pytest.approx(a["train_loss"], rel=0.03)
        assert b["val_loss"] == pytest.approx(a["val_loss"], rel=0.03)
        assert b["lr"] == pytest.approx(a["lr"], rel=1e-9)
        assert b["images_per_s"] > 0
    assert log.count("epoch 2/2") == 1  # one rank logs


def test_one_writer_and_a_plain_checkpoint(runs):
    _, one, two, _ = runs
    cfg = json.loads((two / "config.json").read_text())
    assert cfg["ddp"] == {"world_size": 2, "backend": "gloo", "batch_per_rank": 16.0}
    assert "ddp" not in json.loads((one.run_dir / "config.json").read_text())
    hidden = [p.name for p in two.iterdir() if p.name.startswith(".") and p.name != MARKER]
    assert not hidden  # no temporary files left by a race (the output marker is written once, by rank 0)
    a = torch.load(one.run_dir / "last.pt", weights_only=False)
    b = torch.load(two / "last.pt", weights_only=False)
    assert list(a["model"]) == list(b["model"])  # no DistributedDataParallel "module." prefix
    assert b["epoch"] == 2 and len(b["history"]) == 2
    m = evaluate.evaluate_run(two, progress=False)
    assert m["n"] > 0 and 0 <= m["1nn"] <= 1


def test_citygeo_train_ddp_runs_the_same_job(runs, tmp_path):
    ds, _, two, _ = runs
    from pipeline.cli import main as cli

    run_dir = tmp_path / "cli"
    argv = ddp.train_argv({**ARGS, "dataset": str(ds), "run_dir": str(run_dir), "stop_after": 1})
    env = _env()
    code = subprocess.run([sys.executable, "-c", "import sys; from pipeline.cli import main; "
                           "sys.exit(main(sys.argv[1:]))", "train", *argv, "--ddp", "2"],
                          env=env, capture_output=True, text=True, timeout=150)
    assert code.returncode == 0, code.stderr[-4000:]
    got, ref = _history(run_dir), _history(two)
    assert len(got) == 1 and got[0]["train_loss"] == pytest.approx(ref[0]["train_loss"], rel=1e-5)
    # the DDP run resumes in one process (the data order depends on the global batch only)
    done = train.train_run({**ARGS, "dataset": str(ds), "run_dir": str(run_dir), "threads": 1, "resume": True})
    assert [r["epoch"] for r in done.history] == [1, 2] and done.history[0] == got[0]
    assert done.history[1]["train_loss"] == pytest.approx(ref[1]["train_loss"], rel=0.03)
    assert cli(["train", str(ds), "-o", str(tmp_path / "bad"), "--ddp", "0"]) == 2
    shutil.rmtree(tmp_path / "bad", ignore_errors=True)


def test_shares_of_a_global_batch():
    batch = np.arange(10, 21)  # 11 views over 3 ranks
    shares = [Dist(rank=r, world=3).shard(batch) for r in range(3)]
    assert np.array_equal(np.concatenate([s for s, _ in shares]), batch)
    # DDP averages the ranks' gradients of weight_r * (mean over share_r): every view counts 1 / len(batch)
    for s, w in shares:
        assert w / len(s) / 3 == pytest.approx(1 / len(batch))
    assert [len(s) for s, _ in shares] == [3, 4, 4]
    assert Dist().shard(batch)[1] == 1.0 and Dist().shard(batch)[0] is not None
    with pytest.raises(Exception, match="cannot be shared"):
        Dist(rank=0, world=4).shard(np.arange(3))


def test_train_argv_parses_back_to_the_settings():
    p = argparse.ArgumentParser()
    add_train_arguments(p)
    cfg = train_config(p.parse_args(["ds", "-o", "run", "--task", "c", "--resume", "--no-progress", "--lr", "0.01",
                                     "--image-size", "32x24", "--threads", "2", "--compile"]))
    assert train_config(p.parse_args(ddp.train_argv(cfg))) == cfg
    cmd = ddp.torchrun_command(2, ddp.train_argv(cfg))
    assert "--nproc-per-node=2" in cmd and "--standalone" in cmd
    at = max(i for i, a in enumerate(cmd) if a == "-m")
    assert cmd[at + 1] == "learn" and cmd[at + 2:] == ddp.train_argv(cfg)
