"""docs/photos.md's worked example runs as written: every ``citygeo`` command of its bash block, in order (in this
process, :func:`helpers.docs.run_doc_commands`), in a fresh folder holding the embedded sample at its documented
path; then what the page says they make is there."""

from __future__ import annotations

import json
import shlex
from pathlib import Path

import pandas as pd
import pytest
from helpers.docs import doc_folder, readme_commands, run_doc_commands

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.timeout(900)  # the worked example: AOI, render, train, locate
@pytest.mark.slow
def test_photos_worked_example_runs(tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(doc_folder(tmp_path))
    commands = readme_commands((ROOT / "docs" / "photos.md").read_text())
    assert commands and all(shlex.split(c)[0] == "citygeo" for c in commands), commands
    last = run_doc_commands(commands, capsys)[-1]
    pred = pd.read_parquet(tmp_path / "photo" / "located" / "predictions.parquet")
    assert {"pred_z", "pred_roll_deg", "pred_fov_deg", "roll_deg", "fov_deg", "z"} <= set(pred.columns)
    assert pred.pred_fov_deg.between(45, 80).all() and pred.pred_roll_deg.abs().le(10).all()
    m = json.loads((tmp_path / "photo" / "located" / "metrics.json").read_text())
    assert m["query_kind"] == "labels" and m["score_mode"] == "silhouette" and "fov_err_median_deg" in m
    ans = json.loads(last.strip().splitlines()[-1])
    assert {"x", "y", "lat", "lon", "heading_deg", "pred_roll_deg", "pred_fov_deg", "image"} <= set(ans)
    assert ans["score_mode"] == "silhouette" and ans["image"]["kind"] == "labels"
    meta = json.loads((tmp_path / "photo" / "photo-like" / "render.json").read_text())
    assert len(meta["labels"]["pngs"]) == 2
