"""Issue 13's reproducers, one test each: every one ends in one ``citygeo: error:`` line with exit status 2
(or a skipped-and-counted note), deletes nothing of the user's and runs no code from a data file."""

from __future__ import annotations

import json

import numpy as np
import pytest
from helpers.bundles import BERLIN_CENTER
from helpers.cli import fails

from citygeo import checks
from citygeo.aoi import GridOptions, build_aoi
from citygeo.errors import CityGeoError
from citygeo.settings import GridSpec
from pipeline.cli import main as cli

CENTER = ",".join(f"{v:g}" for v in BERLIN_CENTER)
QUICK = ["--preset", "demo", "--yaw-step", "90", "--pitch", "0", "--margin", "20"]


# -- 4. numbers ------------------------------------------------------------------------------------------
@pytest.mark.parametrize("flags, needle", [
    (["--step", "0"], "--step: must be positive"),
    (["--yaw-step", "0"], "--yaw-step: must be positive"),
    (["--step", "nan"], "--step: must be a finite number"),
    (["--pitch", "nan,0"], "bad range"),
    (["--pitch", "0,95,200"], "pitch: must be in (-90, 90)"),
    (["--camera-height", "nan"], "--camera-height: must be a finite number"),
    (["--camera-height", "-5"], "--camera-height: must be positive"),
    (["--size", "nan"], "must be a finite number"),
    (["--size", "0x10"], "must be in (0,"),
    (["--margin", "-1"], "--margin: must not be negative"),
])
def test_aoi_numbers_are_checked(capsys, berlin_sample, tmp_path, flags, needle):
    out = tmp_path / "a"
    fails(capsys, ["aoi", berlin_sample, "-o", out, "--center-xy", CENTER, "--size", "20", *QUICK, *flags], needle)
    assert not out.exists()


def test_center_xy_nan(capsys, berlin_sample, tmp_path):
    fails(capsys, ["aoi", berlin_sample, "-o", tmp_path / "a", "--center-xy", "nan,5817850"], "--center-xy",
          "finite")


def test_zero_step_is_not_the_preset_default(berlin_sample, tmp_path):
    with pytest.raises(CityGeoError, match="grid step"):
        build_aoi([berlin_sample], tmp_path / "a", center_xy=BERLIN_CENTER, size_m=(20, 20),
                  options=GridOptions(preset="demo", step=0, yaw_step=90, pitch=(0,)))
    with pytest.raises(CityGeoError, match="yaw step"):
        build_aoi([berlin_sample], tmp_path / "a", center_xy=BERLIN_CENTER, size_m=(20, 20),
                  options=GridOptions(preset="demo", step=10, yaw_step=0.0, pitch=(0,)))


@pytest.mark.parametrize("argv, needle", [
    (["train", "ds", "-o", "r", "--lr", "nan"], "--lr: must be a finite number"),
    (["train", "ds", "-o", "r", "--lr", "0"], "--lr: must be positive"),
    (["train", "ds", "-o", "r", "--epochs", "0"], "--epochs: must be at least 1"),
    (["train", "ds", "-o", "r", "--val-fraction", "1"], "--val-fraction: must be in [0, 1)"),
    (["train", "ds", "-o", "r", "--batch-size", "2.5"], "--batch-size: must be a whole number"),
    (["render", "aoi", "-o", "ds", "--fov", "inf"], "--fov: must be a finite number"),
    (["render", "aoi", "-o", "ds", "--depth-far", "-1"], "--depth-far: must be positive"),
    (["render", "aoi", "-o", "ds", "--batch", "0"], "--batch: must be at least 1"),
    (["tiles", "x.gml", "-o", "t", "--bbox", "0,0,1,1", "--tile", "nan"], "--tile: must be a finite number"),
    (["eval", "run", "--batch-size", "-3"], "--batch-size: must be at least 1"),
])
def test_every_command_checks_its_numbers(capsys, argv, needle):
    fails(capsys, argv, needle)


def test_render_size_beyond_memory_is_refused(capsys, tmp_path):
    from helpers.bundles import make_bundle, poses_frame, wall_mesh

    pose = {"x": 0.0, "y": 0.0, "yaw_deg": 0.0, "pitch_deg": 0.0}
    aoi = make_bundle(tmp_path / "aoi", wall_mesh(), poses_frame([pose]))
    fails(capsys, ["render", aoi, "-o", tmp_path / "ds", "--size", "100000x100000", "--quiet"], "at most 65536")
    fails(capsys, ["render", aoi, "-o", tmp_path / "ds", "--size", "60000x60000", "--quiet"],
          "image size 60000x60000", "of memory")
    assert not (tmp_path / "ds").exists()


def test_train_settings_checked_where_they_are_used(tmp_path):
    from learn import train

    cfg = train.TrainConfig(dataset="ds", run_dir=str(tmp_path / "r"), lr=float("nan"), device="cpu")
    with pytest.raises(CityGeoError, match="lr: must be a finite number"):
        train.resolve(cfg, __import__("torch").device("cpu"))


def test_checks_unit():
    assert checks.positive("2.5", "x") == 2.5 and checks.integer(3.0, "n", 1) == 3
    for bad in ("nan", "inf", "-inf", True, None, "1e400"):
        with pytest.raises(CityGeoError):
            checks.finite(bad, "x")
    with pytest.raises(CityGeoError, match="whole number"):
        checks.integer(3.5, "n")
    with pytest.raises(ValueError, match="pitch"):
        GridSpec(step=10, pitch=(float("nan"),))
    with pytest.raises(ValueError, match="camera height"):
        GridSpec(step=10, camera_height=-5)
    assert checks.check_name("k60-s10") == "k60-s10"
    for bad in ("../../ESCAPED", "a/b", ".hidden", "..", "", "a\\b", "x" * 101):
        with pytest.raises(CityGeoError):
            checks.check_name(bad, "aoi name")
    with pytest.raises(CityGeoError, match="of memory"):
        checks.check_memory(1e18, "job")


# -- 3. nothing of the user's is deleted ----------------------------------------------------------------
def test_aoi_rebuild_keeps_what_is_not_its_own(capsys, berlin_sample, tmp_path):
    out = tmp_path / "AOI"
    base = ["aoi", berlin_sample, "-o", out, "--center-xy", CENTER, "--size", "20", *QUICK]
    assert cli([str(a) for a in base]) == 0
    capsys.readouterr()
    (out / "ds").mkdir()
    (out / "ds" / "render.json").write_text("{}")
    (out / "notes.txt").write_text("mine")
    before = (out / "aoi.json").read_bytes()
    fails(capsys, [*base, "--step", "15"], "notes.txt", "ds", "would delete")
    assert (out / "notes.txt").read_text() == "mine" and (out / "ds" / "render.json").is_file()
    assert (out / "aoi.json").read_bytes() == before
    # a bundle holding only its own files is still rebuilt in place
    (out / "notes.txt").unlink()
    (out / "ds" / "render.json").unlink()
    (out / "ds").rmdir()
    assert cli([str(a) for a in [*base, "--step", "15"]]) == 0
    assert json.loads((out / "aoi.json").read_text())["grid"]["step"] == 15.0


# -- 7. path traversal -----------------------------------------------------------------------------------
def test_study_aoi_name_cannot_escape(capsys, tmp_path, berlin_sample):
    cfg = tmp_path / "cfg" / "s.toml"
    cfg.parent.mkdir()
    cfg.write_text(f'[sources]\nb = ["{berlin_sample}"]\n[[aoi]]\nname = "../../ESCAPED"\n'
                   'center_xy = [391490, 5817850]\nsize = 20\n[[grid]]\nstep = 10\n')
    out = tmp_path / "deep" / "study"
    fails(capsys, ["study", cfg, "-o", out, "--quiet"], str(cfg), "aoi name '../../ESCAPED'")
    assert not list(tmp_path.rglob("ESCAPED*"))


@pytest.mark.parametrize("text, needle", [
    ("[[grid]]\nstep = nan\n", "grid 0 step: must be a finite number"),
    ("[[grid]]\nstep = 10\npitch = [0, 95]\n", "pitch: must be in (-90, 90)"),
    ("[[grid]]\nstep = 10\n[train]\nlr = -1.0\n", "train lr: must be positive"),
    ("[[grid]]\nstep = 10\n[render]\nsize = [0, 60]\n", "render size width: must be at least 2"),
    ("seeds = [1.5]|[[grid]]\nstep = 10\n", "seeds: must be a whole number"),
    ("[[grid]]\nstep = 10\nname = 'a/b'\n", "grid name 'a/b'"),
    ("grid = 3|", "malformed study config"),
])
def test_study_config_numbers(tmp_path, berlin_sample, text, needle):
    from pipeline.study.runner import load_config

    cfg = tmp_path / "s.toml"
    top, _, tables = text.rpartition("|")
    cfg.write_text(f'{top}\n[sources]\nb = ["{berlin_sample}"]\n[[aoi]]\ncenter_xy = [391490, 5817850]\nsize = 20\n'
                   + tables)
    with pytest.raises(CityGeoError) as err:
        load_config(cfg)
    assert str(cfg) in str(err.value) and needle in str(err.value), str(err.value)


def test_nothing_non_finite_reaches_a_pose_grid(berlin_sample, tmp_path):
    meta = build_aoi([berlin_sample], tmp_path / "a", center_xy=BERLIN_CENTER, size_m=(20, 20),
                     options=GridOptions(preset="demo", yaw_step=90, pitch=(0, 10), margin=20))
    import pandas as pd

    poses = pd.read_parquet(tmp_path / "a" / "poses.parquet", columns=["x", "y", "z", "yaw_deg", "pitch_deg"])
    assert np.isfinite(poses.to_numpy(float)).all() and meta["grid"]["pitch"] == [0, 10]


# -- 8. errors of the operating system -------------------------------------------------------------------
def test_aoi_full_disk_is_one_error(capsys, berlin_sample, tmp_path, monkeypatch):
    import geopandas as gpd

    def no_space(self, *a, **k):  # what pyarrow raises on a full disk
        raise OSError("[Errno 28] Error writing bytes to file. Detail: [errno 28] No space left on device")

    monkeypatch.setattr(gpd.GeoDataFrame, "to_parquet", no_space)
    fails(capsys, ["aoi", berlin_sample, "-o", tmp_path / "A", "--center-xy", CENTER, "--size", "20", *QUICK],
          "No space left on device")
    assert list(tmp_path.iterdir()) == []  # no bundle, no partial folder
