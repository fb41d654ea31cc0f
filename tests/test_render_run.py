"""The render stage: dataset contract, resume after a kill, shards and merge, bad input, CLI, sheet."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from helpers.bundles import ROOT, berlin_bundle, make_bundle, poses_frame, street_mesh

from citygeo.errors import CityGeoError
from pipeline.cli import main as cli
from render import lean
from render.run import STATE_DIR, render_aoi
from render.store import CHANNELS, ChunkWriter, create_arrays, open_dataset

OPTS = {"image_size_px": (64, 48), "split": "test", "chunk_views": 32, "progress": False}


@pytest.fixture(scope="module")
def aoi(tmp_path_factory):
    return berlin_bundle(tmp_path_factory)


@pytest.fixture(scope="module")
def ref(aoi, tmp_path_factory):
    out = tmp_path_factory.mktemp("ref") / "ds"
    render_aoi(aoi, out, **OPTS)
    return open_dataset(out)


def assert_same_dataset(a, b):
    assert a.meta["views"] == b.meta["views"]
    for name in CHANNELS:
        assert np.array_equal(a.array(name)[:], b.array(name)[:]), name
    pa, pb = a.poses.reset_index(drop=True), b.poses.reset_index(drop=True)
    pd.testing.assert_frame_equal(pa, pb)
    assert a.meta["fingerprint"] == b.meta["fingerprint"]


def test_dataset_contract(ref, aoi):
    m = ref.meta
    for key in ("variant", "size", "fov_deg", "depth_far", "views", "seconds", "views_per_s", "peak_memory_mb",
                "aoi", "channels", "width", "height", "cpu_seconds"):
        assert m.get(key) is not None, key
    assert m["cpu_views"] == m["views"] and m["cpu_seconds"] > 0
    assert m["size"] == [64, 48] and m["fov_deg"] == 60.0 and m["depth_far"] == 500.0
    assert m["rules"]["min_edges"] == 8 and m["rules"]["min_pixels"] == 3 and "edge" in m["rules"]
    n = m["views"]
    for name in CHANNELS:
        arr = ref.array(name)
        assert arr.shape == (n, 48, 64) and arr.chunks[0] == 32
        assert arr.dtype == (np.uint16 if name == "depth" else np.uint8)
    p = ref.poses
    for col in ("pose", "split", "x", "y", "yaw_deg", "pitch_deg", "view", "edge_count", "sky_top_fraction",
                "valid", "reason"):
        assert col in p, col
    bundle = pd.read_parquet(Path(aoi) / "poses.parquet")
    test = bundle[bundle["split"].astype(str) == "test"]
    assert len(p) == len(test) and (p["pose"].to_numpy() == test["pose"].to_numpy()).all()
    inside = ~test["valid"].to_numpy()
    assert inside.any() and (p["view"].to_numpy()[inside] == -1).all()
    assert (p["reason"].to_numpy()[inside] == "inside_building").all()
    rendered = p[p["view"] >= 0]
    assert (rendered["view"].to_numpy() == np.arange(n)).all()
    ok, why = lean.validity(rendered["edge_count"], rendered["sky_top_fraction"])
    assert (rendered["valid"].to_numpy() == ok).all() and (rendered["reason"].to_numpy() == why).all()
    assert 0 < ok.sum() < n
    e, f, d = (ref.read(c, np.arange(n)) for c in CHANNELS)
    assert set(np.unique(e)) <= {0, 1} and set(np.unique(f)) <= {0, 1}
    assert (d[f == 1] < 65535).all()  # building surfaces within the far range here
    assert np.allclose((d[:, 0] == 65535).mean(axis=1)[rendered["sky_top_fraction"] == 1], 1)
    assert not (Path(ref.root) / STATE_DIR).exists()


def test_valid_share_by_rule(ref, aoi, tmp_path):
    """render.json records the valid share and the share each rule rejects, consistent with poses.parquet."""
    p, vs = ref.poses, ref.meta["valid_share"]
    assert set(vs) == {"all", "test"} and ref.meta["rules"]["horizon_edge"] is True
    s = vs["test"]
    assert s["poses"] == len(p) and s["valid"] == int(p["valid"].sum())
    assert s["valid_share"] == pytest.approx(p["valid"].mean(), abs=1e-4)
    for rule in ("inside_building", "few_edges", "little_sky"):
        assert s[rule] == pytest.approx(p["reason"].str.contains(rule).mean(), abs=1e-4), rule
    assert 0 < s["inside_building"] < 1 and s["few_edges"] + s["little_sky"] > 0
    assert s["valid_horizon_counted"] == s["valid_share"]
    assert s["valid_horizon_not_counted"] <= s["valid_horizon_counted"]
    assert p["horizon_edge"].any() and not p.loc[p["view"] < 0, "horizon_edge"].any()
    render_aoi(aoi, tmp_path / "nohz", **OPTS, horizon_edge=False)
    off = open_dataset(tmp_path / "nohz")
    so = off.meta["valid_share"]["test"]
    assert off.meta["rules"]["horizon_edge"] is False
    assert so["valid_share"] == s["valid_horizon_not_counted"] and so["valid_horizon_counted"] == s["valid_share"]
    rendered = off.poses[off.poses["view"] >= 0]
    ok, _ = lean.validity(rendered["edge_count"], rendered["sky_top_fraction"], horizon=rendered["horizon_edge"],
                       horizon_edge=False)
    assert (rendered["valid"].to_numpy() == ok).all()


def test_rerun_skips_and_changed_settings_need_no_resume(ref, aoi, tmp_path):
    out = tmp_path / "ds"
    shutil.copytree(ref.root, out)
    assert render_aoi(aoi, out, **OPTS)["created"] == ref.meta["created"]  # nothing to do
    with pytest.raises(CityGeoError, match="--no-resume"):
        render_aoi(aoi, out, **{**OPTS, "fov_deg": 70.0})
    m = render_aoi(aoi, out, **{**OPTS, "fov_deg": 70.0}, resume=False)
    assert m["fov_deg"] == 70.0 and open_dataset(out).meta["fov_deg"] == 70.0


def test_killed_render_resumes_to_the_same_dataset(ref, aoi, tmp_path):
    out = tmp_path / "killed"
    code = textwrap.dedent(f"""
        import os, signal, sys
        sys.path.insert(0, {str(ROOT)!r})
        from render.run import render_aoi
        def kill(chunk):
            if chunk == 4:
                os.kill(os.getpid(), signal.SIGKILL)
        render_aoi({str(aoi)!r}, {str(out)!r}, image_size_px=(64, 48), split="test", chunk_views=32, progress=False,
             on_chunk=kill)
    """)
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert proc.returncode == -9, proc.stderr
    parts = sorted((out / STATE_DIR).glob("chunk_*.npz"))
    assert 0 < len(parts) < 12
    with pytest.raises(CityGeoError, match="unfinished"):
        open_dataset(out)
    # a chunk caught half-written (not recorded) is garbage on disk: it must be rendered again
    todo = next(c for c in range(12) if not (out / STATE_DIR / f"chunk_{c:06d}.npz").exists())
    bad = out / "images.zarr" / "edges" / "c" / str(todo) / "0" / "0"
    bad.parent.mkdir(parents=True, exist_ok=True)
    bad.write_bytes(b"half a chunk")
    render_aoi(aoi, out, **OPTS)
    assert_same_dataset(open_dataset(out), ref)


def test_interrupted_render_resumes(ref, aoi, tmp_path):
    out = tmp_path / "ctrl_c"

    def stop(chunk):
        if chunk == 2:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        render_aoi(aoi, out, **OPTS, on_chunk=stop)
    assert not (out / "render.json").exists()
    render_aoi(aoi, out, **OPTS, batch=8)  # another batch size changes nothing
    assert_same_dataset(open_dataset(out), ref)


def test_shards_merged_equal_one_run(ref, aoi, tmp_path):
    from render.merge import merge_shards

    shards = []
    for k in range(3):
        out = tmp_path / f"shard{k}"
        m = render_aoi(aoi, out, **OPTS, shard=(k, 3), batch=64)
        assert m["shard"] == [k, 3]
        shards.append(out)
    assert ref.meta["shard"] == [0, 1]
    sizes = [open_dataset(s).meta["views"] for s in shards]
    assert sum(sizes) == ref.meta["views"] and max(sizes) - min(sizes) <= 1
    merged = merge_shards(list(reversed(shards)), tmp_path / "merged", progress=False)
    assert merged["views"] == ref.meta["views"]
    assert_same_dataset(open_dataset(tmp_path / "merged"), ref)
    with pytest.raises(CityGeoError, match="missing 2/3"):
        merge_shards([shards[0], shards[2]], tmp_path / "bad", progress=False)
    with pytest.raises(CityGeoError, match="given twice"):
        merge_shards([shards[0], shards[1], shards[1], shards[2]], tmp_path / "bad", progress=False)
    assert not (tmp_path / "bad").exists()
    merge_shards([ref.root], tmp_path / "one", progress=False)  # an unsharded run is the one shard of 1
    assert_same_dataset(open_dataset(tmp_path / "one"), ref)
    assert cli(["render-merge", *map(str, shards), "-o", str(tmp_path / "m2"), "--quiet"]) == 0
    assert_same_dataset(open_dataset(tmp_path / "m2"), ref)


# -- bad input ----------------------------------------------------------------------------------------------

def test_missing_or_incomplete_bundle(tmp_path, aoi):
    with pytest.raises(CityGeoError, match="no such AOI bundle"):
        render_aoi(tmp_path / "nowhere", tmp_path / "ds", **OPTS)
    broken = tmp_path / "broken"
    shutil.copytree(aoi, broken)
    (broken / "poses.parquet").unlink()
    with pytest.raises(CityGeoError, match="incomplete AOI bundle, missing poses.parquet"):
        render_aoi(broken, tmp_path / "ds", **OPTS)
    assert not (tmp_path / "ds").exists()


def test_no_valid_poses(tmp_path):
    poses = poses_frame([{"x": 0.0, "y": 0.0, "yaw_deg": 0.0, "pitch_deg": 0.0, "valid": False}] * 3)
    b = make_bundle(tmp_path / "aoi", street_mesh(), poses)
    with pytest.raises(CityGeoError, match="no valid poses to render"):
        render_aoi(b, tmp_path / "ds", **{**OPTS, "split": "all"})
    assert not (tmp_path / "ds").exists()


def test_unwritable_output_and_foreign_folder(aoi, tmp_path):
    blocker = tmp_path / "file"
    blocker.write_text("x")
    with pytest.raises(CityGeoError, match="cannot write there|not a folder"):
        render_aoi(aoi, blocker / "ds", **OPTS)
    with pytest.raises(CityGeoError, match="not a folder"):
        render_aoi(aoi, blocker, **OPTS)
    foreign = tmp_path / "mine"
    foreign.mkdir()
    (foreign / "notes.txt").write_text("keep me")
    with pytest.raises(CityGeoError, match="not a citygeo dataset"):
        render_aoi(aoi, foreign, **OPTS)
    assert (foreign / "notes.txt").read_text() == "keep me"


def test_disk_full_mid_render_is_a_clear_error_and_resumes(ref, aoi, tmp_path, monkeypatch):
    import errno

    out = tmp_path / "full"
    write = ChunkWriter.write

    def failing(self, name, chunk, data):
        if chunk == 3:
            raise OSError(errno.ENOSPC, "No space left on device")
        write(self, name, chunk, data)

    monkeypatch.setattr(ChunkWriter, "write", failing)
    with pytest.raises(CityGeoError, match="writing the images failed .No space left on device"):
        render_aoi(aoi, out, **OPTS)
    assert not (out / "render.json").exists()
    monkeypatch.setattr(ChunkWriter, "write", write)
    render_aoi(aoi, out, **OPTS)
    assert_same_dataset(open_dataset(out), ref)


def test_variant_that_cannot_load(aoi, tmp_path):
    with pytest.raises(CityGeoError, match="no_such_variant"):
        render_aoi(aoi, tmp_path / "ds", **OPTS, variant="no_such_variant")
    assert not (tmp_path / "ds" / "render.json").exists()
    with pytest.raises(CityGeoError, match="unfinished"):
        open_dataset(tmp_path / "ds")


def test_bad_settings(aoi, tmp_path):
    from render.run import parse_shard

    with pytest.raises(CityGeoError, match="shard"):
        parse_shard("3/2")
    assert parse_shard("2/4") == (1, 4)
    with pytest.raises(CityGeoError, match="at least 2 pixels"):
        render_aoi(aoi, tmp_path / "ds", **{**OPTS, "image_size_px": (1, 48)})
    with pytest.raises(CityGeoError, match="fewer than 500 shards"):
        render_aoi(aoi, tmp_path / "ds", **OPTS, shard=(0, 500))


# -- store, scalar path, CLI, sheet -------------------------------------------------------------------------

def test_chunk_writer_roundtrip(tmp_path):
    import zarr

    create_arrays(tmp_path, 10, 6, 4, chunk_views=4)
    w = ChunkWriter(tmp_path)
    data = np.random.default_rng(0).integers(0, 65535, (10, 4, 6)).astype(np.uint16)
    for c in range(3):
        w.write("depth", c, data[4 * c:4 * c + 4])
    assert np.array_equal(zarr.open_group(tmp_path / "images.zarr")["depth"][:], data)
    with pytest.raises(ValueError, match="expected"):
        w.write("depth", 2, data[:4])
    g = zarr.open_group(tmp_path / "images.zarr", mode="r+")
    del g["edges"]
    g.create_array("edges", shape=(10, 4, 6), chunks=(4, 4, 6), dtype=np.uint8, compressors=None, fill_value=0)
    w = ChunkWriter(tmp_path)
    assert "edges" not in w._direct  # not bytes + blosc: written through zarr
    w.write("edges", 2, np.ones((2, 4, 6), np.uint8))
    assert g["edges"][8:].all() and not g["edges"][:8].any()


def test_scalar_variant_renders_the_same(aoi, tmp_path):
    opts = {**OPTS, "limit": 12, "split": "train"}
    render_aoi(aoi, tmp_path / "llvm", **opts)
    code = textwrap.dedent(f"""
        import sys
        sys.path.insert(0, {str(ROOT)!r})
        from render.run import render_aoi
        m = render_aoi({str(aoi)!r}, {str(tmp_path / "scalar")!r}, variant="scalar_rgb", image_size_px=(64, 48),
                 split="train", limit=12, chunk_views=32, progress=False)
        print(m["variant"], m["tracer"])
    """)
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.split() == ["scalar_rgb", "aov"]
    a, b = open_dataset(tmp_path / "llvm"), open_dataset(tmp_path / "scalar")
    assert (a.array("faces")[:] == b.array("faces")[:]).mean() > 0.999
    assert (a.array("edges")[:] == b.array("edges")[:]).mean() > 0.999
    assert np.abs(a.array("depth")[:].astype(int) - b.array("depth")[:]).max() <= 8  # float rounding
    assert (a.poses["valid"] == b.poses["valid"]).mean() > 0.9


def test_cli_render_and_sheet(aoi, tmp_path, capsys):
    out = tmp_path / "cli"
    assert cli(["render", str(aoi), "-o", str(out), "--size", "48x36", "--limit", "40", "--split", "train",
                "--quiet", "--json"]) == 0
    cap = capsys.readouterr()
    summary = json.loads(cap.out)
    assert summary["views"] == 40 and summary["variant"]
    vs = summary["valid_share"]["train"]  # the valid share by rule, in the summary line
    assert vs["poses"] == 40 and {"inside_building", "few_edges", "little_sky", "valid_share"} <= set(vs)
    png = tmp_path / "sheet.png"
    assert cli(["sheet", str(out), "-o", str(png), "--n", "6"]) == 0
    import matplotlib.image as mpimg

    img = mpimg.imread(png)
    assert img.shape[0] > 200 and img.shape[1] > 600
    if (~open_dataset(out).poses["valid"] & (open_dataset(out).poses["view"] >= 0)).any():
        assert cli(["sheet", str(out), "-o", str(tmp_path / "inv.png"), "--invalid"]) == 0
    capsys.readouterr()
    assert cli(["render", str(tmp_path / "nope"), "-o", str(out)]) == 2
    assert "no such AOI bundle" in capsys.readouterr().err
    assert cli(["render", str(aoi), "-o", str(out), "--size", "big"]) == 2
    assert "bad image size" in capsys.readouterr().err
    assert cli(["sheet", str(tmp_path / "nope"), "-o", str(png)]) == 2
    assert "no such dataset" in capsys.readouterr().err


def test_cli_module_is_import_light():
    code = ("import sys, render.cli; heavy = [m for m in ('mitsuba', 'drjit', 'zarr', 'torch') if m in sys.modules];"
            " print(heavy)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60,
                         env={**os.environ, "PYTHONPATH": str(ROOT)})
    assert out.stdout.strip() == "[]", out.stderr


def test_render_json_paths_are_relative_and_a_moved_study_still_works(aoi, tmp_path):
    """render.json stores aoi_dir relative to the dataset; open_dataset gives it back absolute, also after the
    dataset and its bundle moved together; an older absolute aoi_dir reads as it is."""
    from learn.plots import load_footprints
    from render.store import RENDER_JSON

    study = tmp_path / "study"
    shutil.copytree(aoi, study / "aoi")
    render_aoi(study / "aoi", study / "ds", **OPTS)
    raw = json.loads((study / "ds" / RENDER_JSON).read_text())
    assert raw["aoi_dir"] == "../aoi"
    shutil.move(study, tmp_path / "moved")
    ds = open_dataset(tmp_path / "moved" / "ds")
    assert ds.meta["aoi_dir"] == str((tmp_path / "moved" / "aoi").resolve())
    footprints, note = load_footprints(ds.meta["aoi_dir"])
    assert note is None and len(footprints) > 0
    # a rerun of the moved dataset is still "done" (its paths do not enter the fingerprint)
    again = render_aoi(tmp_path / "moved" / "aoi", tmp_path / "moved" / "ds", **OPTS)
    assert again["aoi_dir"] == ds.meta["aoi_dir"]
    # an older dataset's absolute path
    raw["aoi_dir"] = str(Path(aoi).resolve())
    (tmp_path / "moved" / "ds" / RENDER_JSON).write_text(json.dumps(raw))
    assert open_dataset(tmp_path / "moved" / "ds").meta["aoi_dir"] == str(Path(aoi).resolve())
