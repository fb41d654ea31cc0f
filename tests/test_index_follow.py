"""An index without its rendered views, float16 descriptors, ``citygeo info INDEX``, and an index that follows
its changed city model (a three-tile index of the embedded Berlin sample, one building made taller)."""

from __future__ import annotations

import gzip
import json
import re
import shutil
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from pipeline.cli import main as cli

# a 150 x 50 m strip in three 50 m tiles (x 391400-391550); the changed building (x 391568-391606) is in the
# margin of the east tile alone
BBOX = "391400,5817800,391550,5817850"
FLAGS = ["--bbox", BBOX, "--tile", "50", "--margin", "30", "--preset", "demo", "--step", "10", "--size", "40x30",
         "--steps", "12", "--calibration", "10", "-q"]
CHANGED = "BLDG_000300000024262e"


def taller(src: Path, dst: Path, building: str = CHANGED, factor: float = 1.6) -> None:
    """``src`` (a .gml.gz) with one building's heights above its lowest point scaled by ``factor``."""
    with gzip.open(src, "rt", encoding="utf-8") as f:
        text = f.read()
    start = text.index(f'<bldg:Building gml:id="{building}"')
    end = text.index("</bldg:Building>", start)
    part = text[start:end]
    lists = re.findall(r"(<gml:posList[^>]*>)([^<]+)(</gml:posList>)", part)
    zs = [float(v) for _, body, _ in lists for v in body.split()[2::3]]
    z0 = min(zs)

    def scale(m: re.Match) -> str:
        v = [float(x) for x in m.group(2).split()]
        v[2::3] = [z0 + (z - z0) * factor for z in v[2::3]]
        return m.group(1) + " ".join(f"{x:.3f}" for x in v) + m.group(3)

    part = re.sub(r"(<gml:posList[^>]*>)([^<]+)(</gml:posList>)", scale, part)
    with gzip.open(dst, "wt", encoding="utf-8") as f:
        f.write(text[:start] + part + text[end:])


@pytest.fixture(scope="module")
def built(tmp_path_factory, berlin_sample) -> dict[str, Path]:
    root = tmp_path_factory.mktemp("follow")
    src = root / "berlin.gml.gz"
    shutil.copy(berlin_sample, src)
    out = root / "idx"
    assert cli(["index", src, "-o", out, *FLAGS]) == 0
    before = {"index": json.loads((out / "index.json").read_text()),
              "views": pd.read_parquet(out / "database" / "views.parquet"),
              "desc": np.load(out / "database" / "descriptors.npy")}
    model, photo_model = root / "model.pt", root / "photo_model.pt"
    shutil.copy(out / "descriptor" / "model.pt", model)
    shutil.copy(out / "photo" / "model.pt", photo_model)
    before["pano"] = np.load(out / "skyline" / "panoramas.npy")
    before["positions"] = pd.read_parquet(out / "skyline" / "positions.parquet")
    before["photo"] = np.load(out / "photo" / "descriptors.npy")
    changed = root / "changed.gml.gz"
    taller(src, changed)
    return {"root": root, "src": src, "out": out, "changed": changed, "model": model, "photo_model": photo_model,
            "before": before}


def test_views_dropped_and_descriptors_float16(built):
    out, meta = built["out"], built["before"]["index"]
    assert not (out / "views").exists()  # dropped once described
    assert meta["views"]["kept"] is False and meta["views"]["dataset"] is None
    assert built["before"]["desc"].dtype == np.float16
    assert meta["database"]["dtype"] == "float16"
    r = meta["retrieval"]
    assert set(r) >= {"backend", "nlist", "nprobe", "pq_m", "why", "bytes"}
    assert r["backend"] == "numpy"  # a few hundred rows: exact search
    assert "views" not in meta["size_by_part"] and meta["size_by_part"]["database"] > 0
    assert meta["size_bytes"] == sum(meta["size_by_part"].values())
    assert len(meta["tile_digests"]) == 3


def test_info_on_an_index(built, capsys):
    out = built["out"]
    assert cli(["info", out, "--json"]) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["complete"] and info["views"]["kept"] is False
    assert info["size_by_part"]["tiles"] > 0 and "views" not in info["size_by_part"]
    assert info["size_bytes"] == sum(info["size_by_part"].values())
    assert info["counts"]["descriptors"] == len(built["before"]["desc"])
    assert info["database"]["dtype"] == "float16" and info["retrieval"]["backend"] == "numpy"
    assert info["settings"]["step"] == 10.0 and info["km2"] == pytest.approx(0.0075)
    assert cli(["info", out]) == 0
    text = capsys.readouterr().err
    assert "citygeo index" in text and "database" in text and "not kept" in text


def test_info_on_a_folder_that_is_not_an_index(tmp_path, capsys):
    (tmp_path / "x").mkdir()
    assert cli(["info", tmp_path / "x"]) == 2
    assert capsys.readouterr().err.count("citygeo: error:") == 1


def test_keep_views_and_a_later_stage_renders_them_again(built, tmp_path):
    """``--keep-views`` keeps them; a later stage that needs them (a longer training) renders them again."""
    out = tmp_path / "idx"
    shutil.copytree(built["out"], out)
    assert cli(["index", built["src"], "-o", out, *FLAGS, "--keep-views"]) == 0  # the views stage runs again
    meta = json.loads((out / "index.json").read_text())
    assert (out / "views" / "render.json").is_file() and meta["views"]["kept"] is True
    assert meta["size_by_part"]["views"] > 0
    np.testing.assert_array_equal(np.load(out / "database" / "descriptors.npy"), built["before"]["desc"])
    shutil.rmtree(out / "views")  # a later stage (another training) must render them again
    longer = [a if a != "12" else "14" for a in FLAGS]
    assert cli(["index", built["src"], "-o", out, *longer]) == 0
    meta = json.loads((out / "index.json").read_text())
    assert meta["descriptor"]["steps"] == 14 and not (out / "views").exists()
    assert meta["counts"]["descriptors"] == len(built["before"]["desc"])


def test_follows_a_changed_model_like_a_fresh_build(built, capsys):
    out = built["out"]
    assert cli(["index", built["changed"], "-o", out, *FLAGS[:-1], "--json"]) == 0
    summary = json.loads(capsys.readouterr().out)
    meta = json.loads((out / "index.json").read_text())
    u = meta["update"]
    assert u == summary["update"] and u["tiles"] == 3 and u["tiles_rebuilt"] == 1 and u["rebuilt"] == ["tile_2_0"]
    assert meta["tile_digests"]["tile_0_0"] == built["before"]["index"]["tile_digests"]["tile_0_0"]
    assert meta["tile_digests"]["tile_2_0"] != built["before"]["index"]["tile_digests"]["tile_2_0"]
    assert not (out / ".update").exists() and not (out / "views").exists()
    for part in ("skyline", "photo"):  # updated, not built afresh
        assert meta["stages"][part]["followed"] and meta["stages"][part]["rebuilt"] == ["tile_2_0"]
    assert cli(["check", out]) == 0  # every part recorded as it now is
    capsys.readouterr()
    # a fresh build of the changed model with the same descriptor and photo descriptor
    fresh = built["root"] / "fresh"
    assert cli(["index", built["changed"], "-o", fresh, *FLAGS, "--descriptor", built["model"],
                "--photo-descriptor", built["photo_model"]]) == 0
    a = pd.read_parquet(out / "database" / "views.parquet")
    b = pd.read_parquet(fresh / "database" / "views.parquet")
    pd.testing.assert_frame_equal(a, b, check_dtype=False)
    da, db = np.load(out / "database" / "descriptors.npy"), np.load(fresh / "database" / "descriptors.npy")
    np.testing.assert_allclose(da.astype(np.float32), db.astype(np.float32), atol=2e-3)
    old = built["before"]
    keep = old["views"]["tile"] != "tile_2_0"
    np.testing.assert_array_equal(da[(a["tile"] != "tile_2_0").to_numpy()], old["desc"][keep.to_numpy()])
    assert not np.array_equal(da[(a["tile"] == "tile_2_0").to_numpy()], old["desc"][(~keep).to_numpy()])
    # the skyline panoramas: the changed tile's positions rebuilt, in a fresh build's order
    pos_a = pd.read_parquet(out / "skyline" / "positions.parquet")
    pos_b = pd.read_parquet(fresh / "skyline" / "positions.parquet")
    pd.testing.assert_frame_equal(pos_a, pos_b)
    pa, pb = np.load(out / "skyline" / "panoramas.npy"), np.load(fresh / "skyline" / "panoramas.npy")
    assert pa.dtype == pb.dtype == np.float16
    np.testing.assert_array_equal(pa, pb)  # NaN where no view saw the bin, in both
    sky_keep = (old["positions"]["tile"] != "tile_2_0").to_numpy()
    np.testing.assert_array_equal(pa[(pos_a["tile"] != "tile_2_0").to_numpy()], old["pano"][sky_keep])
    assert not np.array_equal(pa[(pos_a["tile"] == "tile_2_0").to_numpy()], old["pano"][~sky_keep],
                              equal_nan=True)  # the taller building rises in the east tile's panoramas
    sa = json.loads((out / "skyline" / "skyline.json").read_text())
    assert sa == json.loads((fresh / "skyline" / "skyline.json").read_text())
    # the photo descriptor's rows: the database's, the changed tile's described with the same photo model
    fa, fb = np.load(out / "photo" / "descriptors.npy"), np.load(fresh / "photo" / "descriptors.npy")
    assert fa.dtype == fb.dtype == np.float16 and len(fa) == len(a)
    np.testing.assert_allclose(fa.astype(np.float32), fb.astype(np.float32), atol=2e-3)
    np.testing.assert_array_equal(fa[(a["tile"] != "tile_2_0").to_numpy()], old["photo"][keep.to_numpy()])
    assert (out / "photo" / "model.pt").read_bytes() == built["photo_model"].read_bytes()  # reused
    ma = json.loads((out / "index.json").read_text())
    mb = json.loads((fresh / "index.json").read_text())
    assert ma["counts"] == mb["counts"] and ma["tile_digests"] == mb["tile_digests"]
    assert ma["confidence"]["threshold"] == pytest.approx(mb["confidence"]["threshold"])
    ans_a = pd.read_parquet(out / "calibration" / "answers.parquet")
    ans_b = pd.read_parquet(fresh / "calibration" / "answers.parquet")
    for c in ("pred_x", "pred_y", "pred_yaw_deg", "pred_pitch_deg", "score"):
        np.testing.assert_allclose(ans_a[c].to_numpy(), ans_b[c].to_numpy(), atol=1e-6)
    assert (ans_a["localized"] == ans_b["localized"]).all()
    # run again: nothing to do
    before = (out / "index.json").read_text()
    assert cli(["index", built["changed"], "-o", out, *FLAGS]) == 0
    assert (out / "index.json").read_text() == before


@pytest.mark.parametrize("case", ["lean model", "missing", "no photo channel"])
def test_photo_descriptor_mistakes_are_refused_before_any_write(built, tmp_path, capsys, case):
    """``--photo-descriptor MODEL``: a lean descriptor, a missing file or ``--photo-steps 0`` beside it is one
    error line, and nothing is written."""
    model = {"lean model": built["model"], "missing": tmp_path / "none.pt"}.get(case, built["photo_model"])
    extra = ["--photo-steps", "0"] if case == "no photo channel" else []
    out = tmp_path / "idx"
    assert cli(["index", built["src"], "-o", out, *FLAGS, "--photo-descriptor", model, *extra]) == 2
    err = capsys.readouterr().err
    assert err.count("citygeo: error:") == 1 and "--photo-descriptor" in err
    assert not out.exists()
