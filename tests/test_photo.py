"""Photo-ready queries without a search: label sets, image modes and sizes, the fit, EXIF, corrupt's photo-like
steps and the bad inputs of ``citygeo locate``'s image form (each one clear line)."""

from __future__ import annotations

import json
import math
import struct
import zlib

import numpy as np
import pandas as pd
import pytest
from helpers.datasets import make_dataset
from PIL import Image

from citygeo.errors import CityGeoError
from locate.photo.query import build_query, parse_fov_range
from pipeline.cli import main as cli
from render import label_sets
from render.query_images import binarize, fit_mask, plan_fit, read_picture, role_edges

RUN_SIZE = (80, 60)


# -- label sets --------------------------------------------------------------------------------------------

def _role(ls: label_sets.LabelSet, cid: int) -> str:
    return label_sets.ROLES[ls.roles[cid]]


def test_cityscapes_tables_follow_labels_py():
    cs = label_sets.label_set("cityscapes")
    # ids 0-33 of the published table, plus the lane lines 34-45 of the newest labels.py
    assert sorted(cs.roles) == list(range(46)) and cs.names[11] == "building" and cs.names[33] == "bicycle"
    assert (_role(cs, 11), _role(cs, 23), _role(cs, 7), _role(cs, 8), _role(cs, 22)) == (
        "building", "sky", "ground", "ground", "ground")
    for cid in (0, 4, 12, 13, 17, 20, 21, 24, 26, 33):  # void, wall, fence, pole, sign, vegetation, people, cars
        assert _role(cs, cid) == "unknown", cs.names[cid]
    assert cs.colors[(70, 70, 70)] == 11 and cs.colors[(70, 130, 180)] == 23
    tr = label_sets.label_set("cityscapes-train")
    assert [tr.names[i] for i in range(19)] == [
        "road", "sidewalk", "building", "wall", "fence", "pole", "traffic light", "traffic sign", "vegetation",
        "terrain", "sky", "person", "rider", "car", "truck", "bus", "train", "motorcycle", "bicycle"]
    assert tr.ids("building") == [2] and tr.ids("sky") == [10] and _role(tr, 255) == "unknown"
    assert set(tr.ids("ground")) == {0, 1, 9, 19}


def test_cityscapes_table_equals_cityscapesscripts():
    """ids 0-33 are the published package's table: names, train ids and colours (its PyPI release 2.3.0 lacks
    the lane lines 34-45 of the newest labels.py, which is why the table is kept in render, checked here)."""
    labels = pytest.importorskip("cityscapesscripts.helpers.labels").labels
    cs, tr = label_sets.label_set("cityscapes"), label_sets.label_set("cityscapes-train")
    published = [lab for lab in labels if lab.id >= 0]
    assert len(published) == 34
    for lab in published:
        assert cs.names[lab.id] == lab.name and tuple(lab.color) in cs.colors, lab
        if lab.trainId not in (255, -1):  # the train id's role is the label id's
            assert _role(tr, lab.trainId) == _role(cs, lab.id), lab
            first = next(x for x in published if x.trainId == lab.trainId)
            assert tr.names[lab.trainId] == first.name
    roles = {lab.id: _role(cs, lab.id) for lab in published}
    for lab in labels:  # every flat class is ground, construction is building only for "building", sky is sky
        if lab.id >= 0 and lab.category in ("flat", "sky"):
            assert roles[lab.id] == ("sky" if lab.category == "sky" else "ground"), lab.name
        if lab.id >= 0 and lab.category == "construction":
            assert roles[lab.id] == ("building" if lab.name == "building" else "unknown"), lab.name


def test_ade20k_and_mapillary_tables():
    ade = label_sets.label_set("ade20k")
    assert sorted(ade.roles) == list(range(151)) and ade.names[1] == "wall" and ade.names[150] == "flag"
    assert ade.ids("building") == [2, 26, 49, 80, 85] and ade.ids("sky") == [3]
    assert {7, 12, 10, 14}.issubset(ade.ids("ground"))  # road, sidewalk, grass, earth
    for cid in (0, 1, 5, 9, 13, 21, 94):  # other, wall, tree, windowpane, person, car, pole
        assert _role(ade, cid) == "unknown", ade.names[cid]
    mv = label_sets.label_set("mapillary")
    assert sorted(mv.roles) == list(range(66)) and mv.names[17] == "Building" and mv.names[65] == "Unlabeled"
    assert mv.ids("building") == [17] and mv.ids("sky") == [27] and _role(mv, 13) == "ground"
    assert _role(mv, 30) == "unknown" and _role(mv, 55) == "unknown" and mv.colors[(70, 70, 70)] == 17


def test_label_sets_round_trip_toml_and_errors(tmp_path):
    roles = np.array([[0, 1, 2, 3], [1, 1, 3, 3]], np.uint8)
    for name in label_sets.BUILTIN:
        ls = label_sets.label_set(name)
        assert np.array_equal(label_sets.roles_of(label_sets.encode_roles(roles, ls), ls), roles), name
    toml = tmp_path / "mine.toml"
    toml.write_text('name = "mine"\nbuilding = [5, 6]\nsky = [1]\nground = [2]\n')
    ls = label_sets.label_set(toml)
    assert ls.name == "mine" and ls.ids("building") == [5, 6]
    ids = np.array([[5, 6, 1, 2, 9]])
    assert label_sets.roles_of(ids, ls).tolist() == [[1, 1, 2, 3, 0]]  # 9 is not listed: unknown
    assert np.array_equal(label_sets.roles_of(label_sets.encode_roles(roles, ls), ls), roles)
    # colours of a published palette
    cs = label_sets.label_set("cityscapes")
    rgb = np.array([[[70, 70, 70], [70, 130, 180], [128, 64, 128], [107, 142, 35]]], np.uint8)
    assert label_sets.roles_of(rgb, cs).tolist() == [[1, 2, 3, 0]]
    bad = tmp_path / "bad.toml"
    for text, what in (("building = [1]\nroof = [2]\n", "unknown key"), ("sky = [1]\n", "no building"),
                       ("building = [1]\nsky = [1]\n", "both"), ("building = 'x'\n", "list of whole"),
                       ("building = [", "TOML")):
        bad.write_text(text)
        with pytest.raises(CityGeoError, match=what):
            label_sets.label_set(bad)
    with pytest.raises(CityGeoError, match="unknown label set"):
        label_sets.label_set("coco")
    with pytest.raises(CityGeoError, match="does not define"):
        label_sets.roles_of(np.full((4, 4), 200), cs)  # ids of another label set
    with pytest.raises(CityGeoError, match="no colour table"):
        label_sets.roles_of(rgb, label_sets.label_set("ade20k"))


# -- images of any mode and size ---------------------------------------------------------------------------

def _pattern(w: int = 640, h: int = 480) -> np.ndarray:
    m = np.zeros((h, w), bool)
    m[h // 4:3 * h // 4, w // 8:w // 2] = True
    m[h // 3:h // 2, 5 * w // 8:7 * w // 8] = True
    return m


def _save_modes(m: np.ndarray, root) -> dict[str, object]:
    u8 = m.astype(np.uint8) * 255
    files = {}
    files["1"] = Image.fromarray(m).convert("1")
    files["L"] = Image.fromarray(u8)
    files["01"] = Image.fromarray(m.astype(np.uint8))  # a 0/1 mask
    files["I16"] = Image.fromarray(m.astype(np.uint16) * 65535)
    files["RGB"] = Image.fromarray(np.stack([u8, u8 // 2, u8 // 3], -1))
    rgba = np.zeros((*m.shape, 4), np.uint8)
    rgba[..., :3] = 255
    rgba[..., 3] = u8  # white everywhere, transparent where not set
    files["RGBA"] = Image.fromarray(rgba)
    pal = Image.fromarray(m.astype(np.uint8), "P")
    pal.putpalette([10, 10, 10, 250, 200, 0])
    files["P"] = pal
    files["LA"] = Image.fromarray(np.stack([u8, np.full_like(u8, 255)], -1), "LA")
    out = {}
    for k, im in files.items():
        p = root / f"m_{k}.png"
        im.save(p)
        out[k] = p
    for k in ("L", "RGB"):
        p = root / f"m_{k}.jpg"
        files[k].save(p, quality=85)
        out[k + "jpg"] = p
    return out


def test_every_mode_binarizes_and_fits(tmp_path):
    m = _pattern()
    files = _save_modes(m, tmp_path)
    fit = plan_fit((640, 480), RUN_SIZE)
    assert fit.mode == "none" and fit.fov(60.0) == pytest.approx(60.0)
    want = fit_mask(m, fit, "faces")[0]
    for k, p in files.items():
        pic = read_picture(p, k)
        b = binarize(pic)
        if k.endswith("jpg"):
            assert np.mean(b != m) < 0.01, k
        else:
            assert np.array_equal(b, m), k
        got = fit_mask(b, fit, "faces")[0]
        assert np.mean(got != want) < 0.01 and got.shape == (60, 80), k
    # a line survives downscaling as a one-pixel line; an upscaled thick line is thinned
    line = np.zeros((480, 640), bool)
    line[240, 40:600] = True
    e, _ = fit_mask(line, fit, "edges")
    assert e.sum(axis=0)[10:70].max() == 1 and e.sum() >= 60
    small = np.zeros((30, 40), bool)
    small[15, 5:35] = True
    e2, _ = fit_mask(small, plan_fit((40, 30), RUN_SIZE), "edges")
    assert e2.sum(axis=0)[15:65].max() == 1 and e2.sum() >= 55


def test_fit_crop_pad_and_fov():
    wide = plan_fit((1000, 480), RUN_SIZE)  # wider than 4:3: columns off, a narrower view
    assert wide.mode == "crop" and wide.region == (180, 0, 820, 480)
    fov = math.degrees(2 * math.atan(math.tan(math.radians(30)) * 640 / 1000))
    assert wide.fov(60.0) == pytest.approx(fov) and wide.source_fov(wide.fov(60.0)) == pytest.approx(60.0)
    tall = plan_fit((480, 640), RUN_SIZE)  # portrait: padded with unknown columns, a wider view
    assert tall.mode == "pad" and tall.region[2] - tall.region[0] == 853 and tall.fov(50.0) > 50.0
    m = np.ones((640, 480), bool)
    faces, pad = fit_mask(m, tall, "faces")
    assert pad[:, :16].all() and pad[:, -16:].all() and not pad[:, 20:60].any() and faces[:, 20:60].all()
    assert not (faces & pad).any()
    forced = plan_fit((480, 640), RUN_SIZE, "crop")  # rows off: the horizontal view is kept
    assert forced.region == (0, 140, 480, 500) and forced.fov(50.0) == pytest.approx(50.0)
    with pytest.raises(CityGeoError, match="--fit"):
        plan_fit((10, 10), RUN_SIZE, "stretch")


def _png_header(w: int, h: int) -> bytes:
    def chunk(kind: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))

    ihdr = struct.pack(">IIBBBBB", w, h, 8, 0, 0, 0, 0)
    return b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", zlib.compress(b"\0" * 10)) + chunk(b"IEND", b"")


def test_pixel_limit_before_decoding(tmp_path):
    big = tmp_path / "big.png"
    big.write_bytes(_png_header(20000, 20000))  # 400 M pixels declared over a few bytes
    with pytest.raises(CityGeoError, match="refused"):
        read_picture(big, "--faces big.png")
    with pytest.raises(CityGeoError, match="refused"):
        build_query(camera_size=RUN_SIZE, run_fov=60.0, faces=big)
    (tmp_path / "x.png").write_bytes(b"GIF89a....")
    with pytest.raises(CityGeoError, match="not a PNG or JPEG"):
        read_picture(tmp_path / "x.png", "x")


# -- EXIF ---------------------------------------------------------------------------------------------------

def _jpeg(path, w=400, h=300, orientation=None, tags=None):
    ex = Image.Exif()
    ifd = ex.get_ifd(0x8769)
    if orientation is not None:
        ex[0x0112] = orientation
    for k, v in (tags or {}).items():
        ifd[k] = v
    Image.fromarray(np.zeros((h, w, 3), np.uint8)).save(path, exif=ex)
    return path


def test_exif_focal_lengths(tmp_path):
    from render.exif import photo_camera

    p = photo_camera(_jpeg(tmp_path / "a.jpg", tags={0xA405: 26}))  # a phone's 26 mm equivalent
    half = 21.633 * 400 / 500
    assert p.source == "FocalLengthIn35mmFilm" and p.fov_deg == pytest.approx(
        math.degrees(2 * math.atan(half / 26)), abs=0.01)
    # 4.25 mm lens, 1000 px/mm focal plane, PixelXDimension 4000 for a file scaled to 400 px
    q = photo_camera(_jpeg(tmp_path / "b.jpg", tags={0x920A: 4.25, 0xA20E: 1000.0, 0xA210: 4, 0xA002: 4000}))
    assert q.source.startswith("FocalLength") and q.fov_deg == pytest.approx(
        math.degrees(2 * math.atan(4000 / (2 * 4250))), abs=0.01)
    turned = photo_camera(_jpeg(tmp_path / "c.jpg", orientation=6, tags={0xA405: 26}))
    assert turned.size == (300, 400) and turned.fov_deg < p.fov_deg  # shown as a portrait: narrower across
    with pytest.raises(CityGeoError, match="no focal length"):
        photo_camera(_jpeg(tmp_path / "d.jpg"))
    with pytest.raises(CityGeoError, match="no FocalPlaneXResolution"):
        photo_camera(_jpeg(tmp_path / "e.jpg", tags={0x920A: 4.25}))


# -- label maps to queries ----------------------------------------------------------------------------------

def _label_map(ls_name: str, w: int = 640, h: int = 480) -> np.ndarray:
    ls = label_sets.label_set(ls_name)
    roles = np.full((h, w), label_sets.GROUND, np.uint8)
    roles[: h // 2] = label_sets.SKY
    roles[h // 5:h // 2 + 40, w // 6:w // 2] = label_sets.BUILDING
    roles[h // 3:h // 2 + 40, 3 * w // 5:9 * w // 10] = label_sets.BUILDING
    roles[h // 2:h // 2 + 60, w // 3:w // 3 + 80] = label_sets.UNKNOWN  # a car
    return label_sets.encode_roles(roles, ls)


def test_label_map_query_and_fov(tmp_path):
    lm = tmp_path / "l.png"
    Image.fromarray(_label_map("cityscapes")).save(lm)
    q = build_query(camera_size=RUN_SIZE, run_fov=60.0, labels=lm, label_set_name="cityscapes", fov=66.0)
    m = q.masks
    assert m.kind == "labels" and m.faces.shape == (60, 80) and m.sky is not None and m.unknown is not None
    assert m.faces[20, 15] == 1 and m.sky[5, 40] == 1 and m.unknown[33, 35] == 1
    assert np.array_equal(m.edges, role_edges(np.where(m.unknown > 0, 0, np.where(m.faces > 0, 1, np.where(
        m.sky > 0, 2, 3)))))
    assert not (m.edges & m.unknown).any()
    assert q.camera_fov(60.0) == pytest.approx(66.0)
    # a palette PNG of train ids, 1000 px wide: cropped, the field of view narrows
    tl = tmp_path / "t.png"
    pal = Image.fromarray(_label_map("cityscapes-train", 1000, 480), "P")
    pal.putpalette([v for i in range(256) for v in (i, 255 - i, (7 * i) % 256)])  # distinct colours: ids kept
    pal.save(tl)
    q2 = build_query(camera_size=RUN_SIZE, run_fov=60.0, labels=tl, label_set_name="cityscapes-train",
                     fov=70.0)
    assert q2.fit.mode == "crop" and q2.camera_fov(60.0) < 70.0
    # EXIF from the photo
    photo = _jpeg(tmp_path / "p.jpg", w=640, h=480, tags={0xA405: 28})
    q3 = build_query(camera_size=RUN_SIZE, run_fov=60.0, labels=lm, label_set_name="cityscapes", photo=photo)
    assert q3.fov_source == "exif" and 55 < q3.camera_fov(60.0) < 70
    q4 = build_query(camera_size=RUN_SIZE, run_fov=60.0, labels=lm, label_set_name="cityscapes", fov_range="45:80")
    assert q4.fov_range == (45.0, 80.0) and q4.fov_source == "searched"


def test_bad_inputs_one_clear_error(tmp_path):
    lm = tmp_path / "l.png"
    Image.fromarray(_label_map("cityscapes")).save(lm)
    nob = tmp_path / "nobuilding.png"
    Image.fromarray(np.full((48, 64), 23, np.uint8)).save(nob)  # all sky
    cases = [
        (dict(labels=lm, label_set_name="pascal"), "unknown label set"),
        (dict(labels=nob, label_set_name="cityscapes"), "no pixel of a building class"),
        (dict(labels=lm, label_set_name="cityscapes", fov_range="5:60"), "10 < A < B < 120"),
        (dict(labels=lm, label_set_name="cityscapes", fov_range="50:130"), "10 < A < B < 120"),
        (dict(labels=lm, label_set_name="cityscapes", fov_range="70:50"), "10 < A < B < 120"),
        (dict(labels=lm, label_set_name="cityscapes", photo=_jpeg(tmp_path / "n.jpg")), "no focal length"),
        (dict(labels=lm), "needs --label-set"),
        (dict(labels=lm, label_set_name="cityscapes", faces=lm), "not both"),
    ]
    for kw, what in cases:
        with pytest.raises(CityGeoError, match=what) as err:
            build_query(camera_size=RUN_SIZE, run_fov=60.0, **kw)
        assert "\n" not in str(err.value)
    jpg = tmp_path / "l.jpg"
    Image.fromarray(_label_map("cityscapes")).save(jpg)
    with pytest.raises(CityGeoError, match="lossy"):
        build_query(camera_size=RUN_SIZE, run_fov=60.0, labels=jpg, label_set_name="cityscapes")
    assert parse_fov_range("45:80") == (45.0, 80.0)


# -- corrupt's photo-like steps and label maps --------------------------------------------------------------

def test_corrupt_photo_like_with_label_map(tmp_path, capsys):
    from render.store import open_dataset

    src = make_dataset(tmp_path / "src", width=64, height=48)
    args = ["--recipe", "photo-like", "--label-set", "mapillary", "--seed", "2", "--quiet"]
    assert cli(["corrupt", str(src), "-o", str(tmp_path / "a"), *args]) == 0
    assert cli(["corrupt", str(src), "-o", str(tmp_path / "b"), *args]) == 0
    a, b, s = open_dataset(tmp_path / "a"), open_dataset(tmp_path / "b"), open_dataset(src)
    views = np.arange(int(s.meta["views"]))
    for ch in ("edges", "faces", "depth", "unknown", "labels"):
        assert np.array_equal(a.read(ch, views), b.read(ch, views)), ch
    assert a.meta["labels"]["label_set"] == "mapillary" and a.meta["corruption"]["trees"] == 2
    k1 = a.poses.loc[a.poses.view >= 0, "k1"].to_numpy()
    assert (np.abs(k1) <= 0.1).all() and k1.std() > 0.01
    labels, unknown = a.read("labels", views), a.read("unknown", views)
    mv = label_sets.label_set("mapillary")
    roles = label_sets.roles_of(labels[3], mv)
    assert {int(v) for v in np.unique(labels)} <= set(mv.roles)
    assert (roles[unknown[3] > 0] == label_sets.UNKNOWN).all() and (labels == 30).any() and (labels == 55).any()
    assert np.array_equal(roles == label_sets.BUILDING, a.read("faces", views)[3] > 0)
    # trees are unknown and hide the faces; window outlines only add edges inside faces
    assert unknown.mean() > 0.01 and not (a.read("faces", views)[unknown > 0]).any()
    capsys.readouterr()
    assert cli(["corrupt", str(src), "-o", str(tmp_path / "c"), "--recipe", "nope"]) == 2
    assert "invalid choice" in capsys.readouterr().err
    assert cli(["corrupt", str(src), "-o", str(tmp_path / "d"), "--label-set", "coco"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "unknown label set" in err[0] and not (tmp_path / "d").exists()


def test_degradations_do_what_they_say():
    from render import degrade

    rng = np.random.default_rng(0)
    e = np.zeros((60, 80), np.uint8)
    e[10:50, 20] = 1  # a vertical edge
    e[30, 5:75] = 1  # a horizontal one
    assert degrade.drop_vertical(e, 1.0, rng) == 1 and not e[10:50, 20].any()
    assert np.delete(e[30, 5:75], 15).all()  # the horizontal line stays (but where the vertical one crossed it)
    f = np.zeros((60, 80), np.uint8)
    f[5:40, 10:70] = 1
    e2 = np.zeros_like(f)
    assert degrade.add_windows(e2, f, rng, 1) > 4 and not e2[f == 0].any()
    idx, inside = degrade.distortion_map((60, 80), 60.0, -0.1)
    assert not inside.all() and not inside.reshape(60, 80)[0, 0] and inside.reshape(60, 80)[30, 40]
    idx0, inside0 = degrade.distortion_map((60, 80), 60.0, 0.0)
    assert inside0.all() and np.array_equal(idx0, np.arange(60 * 80))


def test_queries_recipe_draws_camera_columns(tmp_path, capsys):
    from helpers.bundles import berlin_bundle

    class Factory:
        def mktemp(self, name):
            p = tmp_path / name
            p.mkdir()
            return p

    aoi = berlin_bundle(Factory())
    out = tmp_path / "q.parquet"
    assert cli(["queries", str(aoi), "-o", str(out), "--n", "40", "--seed", "3", "--recipe", "photo-like",
                "--json"]) == 0
    t = pd.read_parquet(out)
    assert {"roll_deg", "fov_deg", "z"} <= set(t.columns)
    assert (t.roll_deg.abs() <= 5).all() and t.roll_deg.std() > 1
    assert t.fov_deg.between(50, 75).all() and t.z.between(1.2, 2.2).all() and t.z.std() > 0.1
    summary = json.loads(capsys.readouterr().out)
    assert summary["recipe"] == "photo-like"
