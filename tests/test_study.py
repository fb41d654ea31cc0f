"""`citygeo study` end to end on a tiny grid of the embedded Berlin sample: the table's shape, and reruns
that skip finished cells."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import pytest

from citygeo.errors import CityGeoError
from learn.train import TrainConfig
from pipeline.cli import main as cli
from pipeline.study import runner as study

TINY = """
name = "tiny"
inputs = ["edges", "edges+faces"]
tasks = ["A", "B", "C"]
seeds = [0]

[sources]
berlin = ["{sample}"]

[[aoi]]
name = "kreuzberg"
source = "berlin"
center_xy = [391490, 5817850]
size = [20, 20]

[[grid]]
name = "s10"
step = 10
yaw_step = 45
pitch = "0:6:6"

[render]
size = [40, 30]

[train]
arch = "resnet18-w0.25"
epochs = 1
batch_size = 32
image_size = "40x30"
monitor_views = 32
device = "cpu"
"""


@pytest.fixture(scope="module")
def tiny_study(tmp_path_factory, berlin_sample):
    root = tmp_path_factory.mktemp("study")
    cfg_path = root / "tiny.toml"
    cfg_path.write_text(TINY.format(sample=berlin_sample))
    out = root / "out"
    rc = cli(["study", str(cfg_path), "-o", str(out), "--quiet"])
    assert rc == 0
    return cfg_path, out


def test_study_writes_table1_layout(tiny_study):
    _, out = tiny_study
    md = (out / "results.md").read_text()
    assert "Table 1" in md and "ℓ2 errors" in md and "Valid views per dataset" in md
    header = next(line for line in md.splitlines() if line.startswith("| dataset | input |"))
    assert header.split("|")[3:10] == [f" {c} " for c in ("B 1nn", "A 1nn", "A 3nn", "C 2D D<1", "C 2D D<3",
                                                             "C 4D D<1", "C 4D D<3")]
    rows = list(csv.DictReader((out / "results.csv").open()))
    assert [r["input"] for r in rows] == ["edges", "edges+faces"]  # one dataset x two inputs
    for r in rows:
        assert int(r["valid_train_views"]) > 0 and int(r["valid_test_views"]) > 0
        for col in ("B 1nn", "A 1nn", "A 3nn", "C 2D D<1", "C 2D D<3", "C 4D D<1", "C 4D D<3"):
            assert 0.0 <= float(r[col]) <= 1.0
        assert float(r["A 3nn"]) >= float(r["A 1nn"])
        assert float(r["C 2D D<3"]) >= float(r["C 2D D<1"]) >= float(r["C 4D D<1"])
        assert float(r["C xy mean m"]) > 0
    # the markdown table: 2 inputs + the constant baseline, 7 figures each
    body = [line for line in md.split("## Table 1")[1].split("##")[0].splitlines() if line.startswith("| ")][1:]
    assert len(body) == 3 and "constant baseline" in body[2]
    assert all(len(line.strip("|").split("|")) == 9 for line in body)


def test_study_rerun_skips_finished_cells(tiny_study):
    cfg_path, out = tiny_study
    runs = sorted(out.glob("runs/*/*/*/last.pt"))
    assert len(runs) == 4  # 2 inputs x (true poses, shuffled poses)
    before = {p: p.stat().st_mtime_ns for p in runs + sorted(out.glob("runs/*/*/*/eval_*.json"))}
    res = study.run_study(study.load_config(cfg_path), out, progress=False, quiet=True)
    assert res.stages and all(s["reused"] for s in res.stages)
    assert {p: p.stat().st_mtime_ns for p in before} == before
    # a lost evaluation is the only thing redone
    lost = out.glob("runs/*/edges/true-*/eval_C.json").__next__()
    lost.unlink()
    res = study.run_study(study.load_config(cfg_path), out, progress=False, quiet=True)
    redone = [s["stage"] for s in res.stages if not s["reused"]]
    assert len(redone) == 1 and redone[0].startswith("eval C")
    assert json.loads(lost.read_text())["task"] == "C"


def test_study_config_errors(tmp_path, berlin_sample):
    bad = tmp_path / "bad.toml"
    bad.write_text(TINY.format(sample=tmp_path / "missing.gml"))
    with pytest.raises(CityGeoError, match="does not exist"):
        study.load_config(bad)
    bad.write_text(TINY.format(sample=berlin_sample).replace('inputs = ["edges", "edges+faces"]', 'inputs = ["rgb"]'))
    with pytest.raises(CityGeoError, match="unknown input"):
        study.load_config(bad)
    assert cli(["study", str(tmp_path / "nope.toml"), "-o", str(tmp_path / "o")]) == 2


@pytest.mark.parametrize("name", ["paper_table1", "paper_low_density", "cpu_table1"])
def test_shipped_configs_parse(name):
    from pathlib import Path

    path = Path(__file__).resolve().parents[1] / "configs" / f"{name}.toml"
    import tomllib

    cfg = study.parse_config(tomllib.loads(path.read_text()), path.parent, check_files=name == "cpu_table1")
    assert cfg.datasets() and cfg.inputs and set(cfg.tasks) <= {"A", "B", "C"}


def test_table1_averages_the_aois_of_a_group():
    from pipeline.study import report

    def metrics(a1, c1):
        return {"1nn": a1, "3nn": a1, "D<1_2d": c1, "D<3_2d": c1, "D<1_4d": c1, "D<3_4d": c1,
                "baseline": {"1nn": 0.01, "D<1_2d": 0.02}}

    rows = [{"dataset": f"{name}-s20", "label": name, "block": "Berlin-s20", "block_label": "Berlin (2 AOIs)",
             "input": "edges", "seed": 0, "A": metrics(a1, c1), "C": metrics(None, c1), "B": metrics(b1, None)}
            for name, a1, b1, c1 in (("k", 0.9, 0.2, 0.5), ("m", 1.0, 0.4, 0.7))]
    (e,) = report.aggregate(rows)
    assert e["aois"] == 2 and e["label"] == "Berlin (2 AOIs)"
    assert e["A 1nn"] == pytest.approx(0.95) and e["B 1nn"] == pytest.approx(0.3)
    assert e["C 2D D<1"] == pytest.approx(0.6) and e["baseline C 2D D<1"] == pytest.approx(0.02)
    md = report.table1_markdown([e])
    assert "| Berlin (2 AOIs) | Edges | 0.30 | 0.95 | 0.95 | 0.60 |" in md


def test_paper_table1_has_three_aois_per_block():
    """The paper averages three AOIs in every block, the 800x800 m one included; they do not overlap and lie in
    the nine tiles the header names."""
    import tomllib
    from pathlib import Path

    import shapely

    path = Path(__file__).resolve().parents[1] / "configs" / "paper_table1.toml"
    text = path.read_text()
    cfg = study.parse_config(tomllib.loads(text), path.parent, check_files=False)
    by_size: dict = {}
    for a in cfg.aois:
        by_size.setdefault(tuple(a.size), []).append(a)
    assert sorted(by_size) == [(400.0, 400.0), (800.0, 800.0)]
    big = by_size[(800.0, 800.0)]
    assert len(big) == 3 and len(by_size[(400.0, 400.0)]) == 3 and len({a.group for a in big}) == 1 and big[0].group
    boxes = [shapely.box(a.center_xy[0] - 400, a.center_xy[1] - 400, a.center_xy[0] + 400, a.center_xy[1] + 400)
             for a in big]
    assert all(boxes[i].intersection(boxes[j]).area == 0 for i in range(3) for j in range(i + 1, 3))
    assert all(shapely.box(390000, 5817000, 393000, 5820000).contains(b) for b in boxes)
    grids = {}
    for a, g in cfg.datasets():
        grids.setdefault(a.name, set()).add(g.name)
    assert all(grids[a.name] == {"s20"} for a in big)  # the paper's 800 m block: step 20 only
    assert "three 800x800 m AOIs" in text and "one AOI" not in text


SAME_PRESET = """
name = "same"
inputs = ["edges+faces"]
tasks = ["A"]

[sources]
berlin = ["{sample}"]

[[aoi]]
name = "kreuzberg"
center_xy = [391490, 5817850]
size = [20, 20]

[[grid]]
step = 10
yaw_step = 90
pitch = [0]

[render]
size = [80, 60]

[train]
preset = "cpu-small"
epochs = 1
batch_size = 16
monitor_views = 8
device = "cpu"
threads = 1
"""


def test_study_and_cli_resolve_the_same_settings(tmp_path, berlin_sample, monkeypatch):
    """A study naming a preset and ``citygeo train`` given the same preset and flags write the same settings
    into config.json (the study once laid the device's ``cpu`` preset under the named one: ``cpu-small`` then
    trained at the ``cpu`` preset's 80x60 whatever the render size)."""
    import torch

    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    cfg_path = tmp_path / "same.toml"
    cfg_path.write_text(SAME_PRESET.format(sample=berlin_sample))
    res = study.run_study(study.load_config(cfg_path), tmp_path / "out", progress=False, quiet=True, write=False)
    run = Path(res.rows[0]["runs"]["true"])
    assert cli(["train", str(res.datasets[0].dataset_dir), "-o", str(tmp_path / "cli"), "--task", "C", "--input",
                "edges+faces", "--preset", "cpu-small", "--epochs", "1", "--batch-size", "16", "--monitor-views",
                "8", "--device", "cpu", "--threads", "1", "--quiet"]) == 0
    by_study, by_cli = (json.loads((r / "config.json").read_text()) for r in (run, tmp_path / "cli"))
    own = {"run_dir", "resume", "progress"}  # where and how each was started, not what it trained
    settings = sorted(k for k in TrainConfig.__dataclass_fields__ if k not in own)
    assert {k: by_study.get(k) for k in settings} == {k: by_cli.get(k) for k in settings}
    assert by_study["preset"] == "cpu-small" and by_study["image_size"] is None  # the store's 80x60, as named
