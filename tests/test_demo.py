"""`citygeo demo` on a tiny setting: the report is written with every figure linked and present, and a
rerun reuses every stage."""

from __future__ import annotations

import json
import re

import pytest

from pipeline.cli import main as cli

TINY = ["--aoi-size", "20", "--step", "10", "--yaw-step", "45", "--pitch", "0,6", "--render-size", "40x30",
        "--epochs", "1", "--device", "cpu", "--train-option", "monitor_views=32", "--localize", "3", "--quiet"]


@pytest.mark.timeout(1200)  # the whole study, two trainings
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
    loc = report.split("## Localizing unseen views")[1].split("\n## ")[0]
    for row in ("| network |", "| retrieval |", "| network + refine |", "| network + retrieval + refine |"):
        assert loc.count(row) == 4, row  # one table per query set: clean, higher, other fov, corrupted
    assert "localization.png" in names
    # the Time section says what the machine is (its measured matmul rate) and what share of it training used
    first = json.loads((out / "timings.json").read_text())["calls"][0]
    assert first["machine"]["matmul_gflops"] > 0 and first["machine"]["threads"] >= 1
    time_section = report.split("## Time")[1]
    assert f"**{first['machine']['matmul_gflops']:.0f} GFLOP/s**" in time_section
    train_rows = [line for line in time_section.splitlines() if line.startswith("| train ")]
    assert len(train_rows) == 2 and all("training images/s (" in r and "% of the matmul rate)" in r
                                        for r in train_rows)
    trained = [st for st in first["stages"] if st["stage"].startswith("train ")]
    assert all(0.0005 < st["gflop_per_image"] < 0.05 for st in trained)  # resnet18-w0.25 at 40x30: ~0.019

    # a rerun reuses every stage and records that it did
    assert cli(["demo", "-o", str(out), *TINY]) == 0
    calls = json.loads((out / "timings.json").read_text())["calls"]
    assert len(calls) == 2 and all(s["reused"] for s in calls[1]["stages"])
    time_section = (out / "report.md").read_text().split("## Time")[1]
    assert "| 2 |" in time_section and "| 1 |" in time_section  # both calls listed, stages from call 1
