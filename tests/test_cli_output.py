"""One CLI output convention: human text on stderr, ``--json`` one JSON object on stdout, ``-q``/``-v`` the log
level, the exit statuses documented (``citygeo --help``, README)."""

from __future__ import annotations

import json
import logging
import re
from pathlib import Path

import pytest
from helpers.datasets import make_dataset

from citygeo.cliargs import EXIT_CODES
from pipeline.cli import COMMANDS, build_parser
from pipeline.cli import main as cli

ROOT = Path(__file__).resolve().parents[1]
ONE_BUILDING = "berlin_moabit_1bldg_citygml2.gml.gz"


def run_json(capsys, argv: list) -> tuple[dict, str]:
    """Run ``argv`` with ``--json``: exit 0, stdout one JSON object (returned with stderr)."""
    capsys.readouterr()
    assert cli([str(a) for a in argv] + ["--json"]) == 0, argv
    cap = capsys.readouterr()
    doc = json.loads(cap.out)
    assert isinstance(doc, dict), cap.out  # one object: json.loads reads the whole of stdout
    return doc, cap.err


def run_text(capsys, argv: list) -> str:
    """Run ``argv`` without ``--json``: exit 0, nothing on stdout; returns stderr (the human text)."""
    capsys.readouterr()
    assert cli([str(a) for a in argv]) == 0, argv
    cap = capsys.readouterr()
    assert cap.out == "", cap.out
    return cap.err


@pytest.mark.parametrize("command", sorted(COMMANDS))
def test_every_command_has_json_quiet_and_verbose(command, capsys):
    assert cli([command, "--help"]) == 0
    helptext = capsys.readouterr().out
    for flag in ("--json", "-q, --quiet", "-v, --verbose"):
        assert flag in helptext, (command, flag)


def test_help_and_readme_list_the_exit_codes(capsys):
    with pytest.raises(SystemExit):
        build_parser().parse_args(["--help"])
    out = capsys.readouterr().out
    readme = (ROOT / "README.md").read_text()
    for code in EXIT_CODES:
        assert re.search(rf"^\s+{code}\s+\S", out, re.M), code
        assert re.search(rf"^\| `?{code}`? \|", readme, re.M), code
    assert "1" in str(EXIT_CODES) and "internal error" in EXIT_CODES[1]


def test_city_commands(capsys, data_dir, berlin_sample, tmp_path):
    info, _ = run_json(capsys, ["info", data_dir / ONE_BUILDING])
    assert info["buildings"] == 1
    assert "citygml 2.0" in run_text(capsys, ["info", data_dir / ONE_BUILDING])
    square = [[13.4, 52.5], [13.4001, 52.5], [13.4001, 52.5001], [13.4, 52.5001], [13.4, 52.5]]
    (tmp_path / "one.geojson").write_text(json.dumps({"type": "FeatureCollection", "features": [
        {"type": "Feature", "properties": {"building": "yes"}, "geometry": {"type": "Polygon",
                                                                          "coordinates": [square]}}]}))
    ex, err = run_json(capsys, ["extrude", tmp_path / "one.geojson", "-o", tmp_path / "one.city.json"])
    assert ex["buildings"] == 1 and "extrude" in err and "1 buildings" in err
    assert "1 watertight" in run_text(capsys, ["extrude", tmp_path / "one.geojson", "-o", tmp_path / "two.city.json"])
    aoi = tmp_path / "aoi"
    opts = ["--center-xy", "391490,5817850", "--size", "30x20", "--preset", "demo", "--step", "10", "--yaw-step",
            "90", "--pitch", "0"]
    meta, err = run_json(capsys, ["aoi", berlin_sample, "-o", aoi, *opts])
    assert meta["aoi"] == str(aoi) and meta["counts"]["train_poses"] == 4 * 3 * 4 and "AOI bundle" in err
    index, err = run_json(capsys, ["tiles", berlin_sample, "-o", tmp_path / "tiles", "--bbox",
                                   "391470,5817840,391510,5817860", "--tile", "20", "--preset", "demo", "--yaw-step",
                                   "90", "--pitch", "0", "--margin", "10"])
    assert len(index["tiles"]) == 2 and "tiles of 20 m built" in err
    q, err = run_json(capsys, ["queries", aoi, "-o", tmp_path / "q.parquet", "--n", "3"])
    assert q["n"] == 3 and "wrote 3 poses" in err
    # -q: nothing but warnings; the JSON still comes
    capsys.readouterr()
    assert cli(["queries", str(aoi), "-o", str(tmp_path / "q2.parquet"), "--n", "2", "-q", "--json"]) == 0
    cap = capsys.readouterr()
    assert json.loads(cap.out)["n"] == 2 and cap.err == ""
    # -v: the citygeo logger at DEBUG (the resolved arguments show); -q: WARNING; neither: INFO
    for flags, level in ((["-v"], logging.DEBUG), (["-q"], logging.WARNING), ([], logging.INFO)):
        capsys.readouterr()
        assert cli(["info", str(data_dir / ONE_BUILDING), "--json", *flags]) == 0
        assert logging.getLogger("citygeo").level == level, flags
        err = capsys.readouterr().err
        assert ("info {" in err and "'crs': 'None'" in err) == (flags == ["-v"]), (flags, err)


def test_render_commands(capsys, berlin_sample, tmp_path):
    aoi = tmp_path / "aoi"
    assert cli(["aoi", str(berlin_sample), "-o", str(aoi), "--center-xy", "391490,5817850", "--size", "30x20",
                "--preset", "demo", "--step", "10", "--yaw-step", "90", "--pitch", "0", "-q"]) == 0
    tiny = ["--size", "16x12", "--limit", "4", "--split", "train", "-q"]
    ds, _ = run_json(capsys, ["render", aoi, "-o", tmp_path / "ds", *tiny])
    assert ds["dataset"] == str(tmp_path / "ds") and ds["views"] == 4
    err = run_text(capsys, ["render", aoi, "-o", tmp_path / "ds2", *tiny[:-1]])
    assert "render: " in err and "4 views" in err
    for k in (1, 2):
        assert cli(["render", str(aoi), "-o", str(tmp_path / f"s{k}"), "--shard", f"{k}/2", *tiny]) == 0
    merged, err = run_json(capsys, ["render-merge", tmp_path / "s1", tmp_path / "s2", "-o", tmp_path / "m"])
    assert merged["views"] == 4 and "render-merge: " in err
    sheet, err = run_json(capsys, ["sheet", tmp_path / "ds", "-o", tmp_path / "sheet.png", "--n", "2"])
    assert sheet["sheet"] == str(tmp_path / "sheet.png") and "sheet: wrote" in err
    bad, err = run_json(capsys, ["corrupt", tmp_path / "ds", "-o", tmp_path / "bad", "--edge-drop", "0.5"])
    assert bad["views"] == 4 and bad["corruption"]["edge_drop"] == 0.5 and "corrupt: wrote" in err


def test_learn_commands(capsys, tmp_path):
    ds = make_dataset(tmp_path / "ds", pitch=(0.0,), chunk_views=64)
    run = tmp_path / "run"
    res, err = run_json(capsys, ["train", ds, "-o", run, "--task", "A", "--input", "edges", "--epochs", "1",
                                 "--arch", "resnet18-w0.25", "--batch-size", "32", "--monitor-views", "0",
                                 "--device", "cpu", "--preset", "none", "-q"])
    assert res["epochs_done"] == 1 and res["run_dir"] == str(run) and res["finished"] is True
    m, err = run_json(capsys, ["eval", run, "--device", "cpu"])
    assert m["task"] == "A" and "1nn" in m and "1nn" in err  # the metrics as text on stderr too
    out, err = run_json(capsys, ["map", run, "-o", tmp_path / "map.png", "--device", "cpu"])
    assert out["map"] == str(tmp_path / "map.png") and (tmp_path / "map.png").is_file() and "map: wrote" in err
    exp, err = run_json(capsys, ["export", run, "-o", tmp_path / "exp"])
    assert exp["weights"] == str(tmp_path / "exp" / "model.safetensors") and "export:" in err
    assert cli(["locate", str(run)]) == 2  # a user's mistake: one error line, nothing on stdout
    cap = capsys.readouterr()
    assert cap.out == "" and cap.err.startswith("citygeo: error: nothing to localize")


def test_pipeline_commands(capsys, tmp_path):
    plan, err = run_json(capsys, ["study", ROOT / "configs" / "cpu_table1.toml", "-o", tmp_path / "s", "--dry-run"])
    assert plan["dry_run"] is True and plan["cells"] >= 1 and plan["datasets"] and "cells: inputs" in err
    assert cli(["demo", "-o", str(tmp_path / "d"), "--localize", "-1", "--json"]) == 2  # no half-written JSON
    cap = capsys.readouterr()
    assert cap.out == "" and "--localize" in cap.err and cap.err.startswith("citygeo: error:")
