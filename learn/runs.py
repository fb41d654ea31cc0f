"""The run folder: what ``citygeo train`` writes and ``citygeo eval`` reads (the role bundle.py has for AOIs).

Run folder::

    config.json      every setting (resolved), the data sizes, versions; written last: its presence means
                     the folder is whole
    views.parquet    the training views: view, pose, role (fit / val), label_pose (the pose of its label;
                     differs from ``pose`` for task B)
    last.pt          model, optimizer, schedule and history after the last finished epoch (atomic)
    best.pt          the epoch with the lowest validation loss (atomic)
    metrics.jsonl    one line per epoch: losses, validation and monitoring metrics, images/s
    curves.png       learning curves

Tasks: A and C train alike (true labels) and differ in the checkpoint kept by default (C: the best epoch
on validation, A: the last); B trains on shuffled labels.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from citygeo.errors import CityGeoError
from citygeo.io import OutputKind, read_json, write_text
from learn.datafiles import TASKS as TASKS  # re-exported: where the run-folder format names its tasks
from learn.datafiles import read_run_config

CONFIG_JSON = "config.json"
VIEWS = "views.parquet"
LAST = "last.pt"
BEST = "best.pt"
METRICS = "metrics.jsonl"
CURVES = "curves.png"
SELECTIONS = ("auto", "best", "last")


def is_run(folder: Path) -> bool:
    """A run folder made before output markers: its config.json names a task and an architecture."""
    cfg = read_json(Path(folder) / CONFIG_JSON, missing_ok=True)
    return isinstance(cfg, dict) and "task" in cfg and "arch" in cfg


RUN_KIND = OutputKind("run", "a training run", (CONFIG_JSON, VIEWS, LAST, BEST, METRICS, "curves.*", "eval_*.json",
                                                "metrics*.json", "predictions*.parquet", "export"), legacy=is_run)
"""The output rule's kind of a run folder (:mod:`citygeo.io`): what train, eval and export write into it."""


def resolve_select(select: str, task: str) -> str:
    """``best`` or ``last``: ``auto`` is the best epoch on validation for task C, the last for A and B."""
    return select if select != "auto" else ("best" if task == "C" else "last")


def read_config(run_dir: str | Path) -> dict[str, Any]:
    """A run's config.json; a clear error where the folder is not a training run."""
    path = Path(run_dir) / CONFIG_JSON
    if not path.is_file():
        raise CityGeoError(f"{run_dir}: not a training run (no config.json); train one with `citygeo train`")
    return read_run_config(path)  # checked field by field: one error naming the bad ones


def checkpoint_path(run_dir: str | Path, checkpoint: str | None = None) -> Path:
    """The checkpoint file of a run: ``best``, ``last``, a path, or None for the run's selection
    (``select_resolved`` in config.json; ``last`` where it names none). ``best`` falls back to ``last``
    when no epoch was kept as best; the run's selection falls back to whatever checkpoint exists."""
    run_dir = Path(run_dir)
    cfg = run_dir / CONFIG_JSON
    sel = checkpoint or (read_json(cfg, missing_ok=True) or {}).get("select_resolved", "last")
    if checkpoint is None and sel not in ("best", "last"):  # a damaged config never names a file to load
        sel = "last"
    if sel not in ("best", "last"):
        return Path(sel)
    cand = [run_dir / f"{sel}.pt", run_dir / LAST] + ([] if checkpoint else [run_dir / BEST])
    found = next((c for c in cand if c.is_file()), None)
    if found is None:
        raise CityGeoError(f"{run_dir}: no checkpoint (best.pt / last.pt) in this run folder")
    return found


def load_checkpoint(path: str | Path) -> dict[str, Any]:
    """A checkpoint file, or a run folder's selected checkpoint (read as data only: :mod:`learn.checkpoint`)."""
    from learn.checkpoint import load_checkpoint_file

    p = Path(path)
    if p.is_dir():
        p = checkpoint_path(p)
    ckpt = load_checkpoint_file(p)
    ckpt["path"] = str(p)
    return ckpt


def save_checkpoint(state: dict[str, Any], path: Path) -> None:
    """``torch.save`` atomically (never a half-written checkpoint), plain data only (:mod:`learn.checkpoint`)."""
    from learn import checkpoint

    checkpoint.save_checkpoint(state, path)


def read_history(run_dir: str | Path) -> list[dict[str, Any]]:
    """The rows of ``metrics.jsonl`` (none when there is no such file)."""
    path = Path(run_dir) / METRICS
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()] if path.is_file() else []


def write_history(run_dir: Path, history: list[dict[str, Any]]) -> None:
    """``metrics.jsonl``, one JSON line per epoch, atomically."""
    write_text(Path(run_dir) / METRICS, "".join(json.dumps(row) + "\n" for row in history))


def run_finished(run_dir: str | Path, epochs: int) -> bool:
    """Whether the run folder holds a finished training of ``epochs`` epochs (last.pt and that many rows)."""
    run_dir = Path(run_dir)
    if not (run_dir / LAST).is_file():
        return False
    return len(read_history(run_dir)) >= epochs
