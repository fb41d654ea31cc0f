"""`citygeo demo` on a tiny setting: the report is written with every figure linked and present, and a
rerun reuses every stage."""

from __future__ import annotations

import json
import re

from pipeline.cli import main as cli

TINY = ["--aoi-size", "20", "--step", "10", "--yaw-step", "45", "--pitch", "0,6", "--render-size", "40x30",
        "--epochs", "1", "--device", "cpu", "--train-option", "monitor_views=32", "--quiet"]


def test_demo_report_links_every_figure(tmp_path):
    out = tmp_path / "demo"
    assert cli(["demo", "-o", str(out), *TINY]) == 0
    report = (out / "report.md").read_text()
    links = set(re.findall(r"\]\(([^)]+\.png)\)", report))
    names = {link.split("/")[-1] for link in links}
    assert {"contact_sheet.png", "sampling_map.png", "distinctiveness_C.png", "curves_true_poses.png",
            "curves_shuffled_poses.png"} <= names
    for link in links:
        path = out / link
        assert path.is_file() and path.stat().st_size > 5000, link
        assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    for col in ("B 1nn", "A 1nn", "A 3nn", "C 2D D<1", "C 2D D<3", "C 4D D<1", "C 4D D<3"):
        assert col in report
    assert "constant baseline" in report and "Reduced from the paper" in report
    assert "Do the paper's findings hold" in report
    assert "20 x 20 m" in report and "resnet18-w0.25" in report
    assert (out / "results.csv").is_file()

    # a rerun reuses every stage and records that it did
    assert cli(["demo", "-o", str(out), *TINY]) == 0
    calls = json.loads((out / "timings.json").read_text())["calls"]
    assert len(calls) == 2 and all(s["reused"] for s in calls[1]["stages"])
    time_section = (out / "report.md").read_text().split("## Time")[1]
    assert "| 2 |" in time_section and "| 1 |" in time_section  # both calls listed, stages from call 1
