"""Pose tables checked against their AOI (issue 21, reproducer 9): the documented ranges, inside the AOI's
extent, the same CRS; one error naming the rows and their count, or ``--skip-invalid`` to drop and count them."""

from __future__ import annotations

import json

import geopandas as gpd
import pytest
from helpers.cli import fails
from helpers.pipeline import tiny_pipeline

from citygeo.bundle import read_bundle
from citygeo.queries import read_pose_table
from pipeline.cli import main as cli


@pytest.fixture(scope="module")
def p(tmp_path_factory):
    return tiny_pipeline(tmp_path_factory)


BAD = {
    "pitch 90": (lambda t: t.assign(pitch_deg=90.0), "pitch_deg outside (-90, 90)"),
    "pitch 1000": (lambda t: t.assign(pitch_deg=1000.0), "pitch_deg outside (-90, 90)"),
    "x + 5000 m": (lambda t: t.assign(x=t.x + 5000), "x outside the AOI's extent"),
    "x = y = 1e30": (lambda t: t.assign(x=1e30, y=1e30), "y outside the AOI's extent"),
    "z = 1e9": (lambda t: t.assign(z=1e9), "z outside (0, 1000]"),
    "yaw 1e20": (lambda t: t.assign(yaw_deg=1e20), "yaw_deg outside"),
}


@pytest.mark.parametrize("case", sorted(BAD))
def test_render_refuses_poses_out_of_range(p, tmp_path, capsys, case):
    change, needle = BAD[case]
    path = tmp_path / "bad.parquet"
    change(gpd.read_parquet(p.poses)).to_parquet(path)
    fails(capsys, ["render", p.aoi, "--poses", path, "-o", tmp_path / "Q", "--size", "40x30"], str(path),
          "8 of 8 poses are out of range", needle, "--skip-invalid")
    assert not (tmp_path / "Q").exists()


def test_another_aois_queries_are_refused(p, tmp_path, capsys):
    other = tmp_path / "other.parquet"
    t = gpd.read_parquet(p.poses)
    t.assign(x=t.x + 300, y=t.y - 200).to_parquet(other)  # the queries of an AOI beside this one
    fails(capsys, ["render", p.aoi, "--poses", other, "-o", tmp_path / "Q", "--size", "40x30"], "out of range")
    t.set_crs("EPSG:32633", allow_override=True).to_parquet(tmp_path / "utm.parquet")  # same numbers, other CRS
    fails(capsys, ["render", p.aoi, "--poses", tmp_path / "utm.parquet", "-o", tmp_path / "Q"], "WGS 84 / UTM")


def test_some_rows_out_named_and_skipped_with_skip_invalid(p, tmp_path, capsys):
    path = tmp_path / "some.parquet"
    t = gpd.read_parquet(p.poses)
    t.loc[[1, 3], "pitch_deg"] = 90.0
    t.loc[5, "z"] = 1e9
    t.to_parquet(path)
    fails(capsys, ["render", p.aoi, "--poses", path, "-o", tmp_path / "Q", "--size", "40x30"],
          "3 of 8 poses", "rows 1, 3, 5", "pitch_deg outside (-90, 90): 2", "z outside (0, 1000] m above the ground: 1")
    assert cli(["render", str(p.aoi), "--poses", str(path), "-o", str(tmp_path / "Q"), "--size", "40x30",
                "--skip-invalid", "-q"]) == 0
    meta = json.loads((tmp_path / "Q" / "render.json").read_text())
    assert meta["views"] == 5 and sum(meta["skipped_poses"].values()) == 3
    table = read_pose_table(path, read_bundle(p.aoi), skip_invalid=True)
    assert len(table) == 5 and table.attrs["skipped"] == {"pitch_deg outside (-90, 90)": 2,
                                                          "z outside (0, 1000] m above the ground": 1}
