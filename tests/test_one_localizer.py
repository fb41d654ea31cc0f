"""One localizer for every query form and every map: an AOI run and an index of the Berlin sample, each asked with
lean views, corrupted and label-map datasets, label-map and mask PNGs, a photo with EXIF, a PHOTOS folder; the
answer-side rules (a prior bounds the answer, an empty prior disc, the figure, resumable outputs); the candidate
interface (fusion by rank, the truth's rank, the stage that lost a miss)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import geopandas as gpd
import numpy as np
import pandas as pd
import pytest
from PIL import Image

from pipeline.cli import main as cli

SIZE = (40, 30)
INDEX_FLAGS = ["--bbox", "391400,5817800,391500,5817850", "--tile", "50", "--margin", "60", "--preset", "demo",
               "--step", "10", "--size", "40x30", "--steps", "12", "--calibration", "10", "-q"]
JSON_KEYS = {"x", "y", "crs", "lat", "lon", "heading_deg", "yaw_deg", "pitch_deg", "fov_deg", "roll_deg", "confidence",
             "localized", "reason", "alternatives", "ms", "network", "prior"}


@pytest.fixture(scope="module")
def maps(tmp_path_factory, berlin_sample):
    """An index (two 50 m tiles) and an AOI run (2 epochs), each with a query set rendered over it."""
    from helpers.bundles import berlin_bundle

    from learn.train import train_run
    from render.run import render_aoi

    root = tmp_path_factory.mktemp("one")
    idx = root / "idx"
    assert cli(["index", berlin_sample, "-o", idx, *INDEX_FLAGS]) == 0
    assert cli(["queries", idx, "-o", root / "iq.parquet", "--n", "10", "--seed", "5", "--gps-error", "20"]) == 0
    assert cli(["render", idx, "--poses", root / "iq.parquet", "-o", root / "IQ", "-q"]) == 0
    aoi = berlin_bundle(tmp_path_factory)
    render_aoi(aoi, root / "grid", image_size_px=SIZE, progress=False)
    train_run({"dataset": str(root / "grid"), "run_dir": str(root / "run"), "task": "C", "input": "edges+faces",
               "arch": "resnet18-w0.25", "epochs": 2, "batch_size": 32, "lr": 3e-3, "orientation": "circle",
               "orientation_weight": 3.0, "progress": False, "monitor_views": 0, "threads": 1})
    assert cli(["queries", aoi, "-o", root / "aq.parquet", "--n", "8", "--seed", "4"]) == 0
    assert cli(["render", aoi, "--poses", root / "aq.parquet", "-o", root / "AQ", "--size", "40x30", "-q"]) == 0
    return {"index": (idx, root / "IQ"), "aoi": (root / "run", root / "AQ"), "root": root}


def _files(ds_dir: Path, out: Path, tag: str) -> dict[str, Path]:
    """A view of a query set as mask PNGs, a label map 4x its size (cityscapes train ids) and a photo with
    EXIF (a 35 mm focal length and a GPS fix 10 m from the truth, 20 m accuracy)."""
    from citygeo.crs import parse_crs, to_wgs84
    from render.store import open_dataset

    ds = open_dataset(ds_dir)
    row = ds.poses[ds.poses.valid].iloc[0]
    v = int(row.view)
    e, f = ds.read("edges", [v])[0], ds.read("faces", [v])[0]
    paths = {k: out / f"{tag}_{k}" for k in ("e.png", "f.png", "l.png", "p.jpg")}
    Image.fromarray(e * 255).save(paths["e.png"])
    Image.fromarray(f * 255).save(paths["f.png"])
    h = f.shape[0]
    lab = np.where(f > 0, 2, np.where(np.arange(h)[:, None] < h // 2, 10, 0)).astype(np.uint8)  # train ids
    big = Image.fromarray(lab).resize((lab.shape[1] * 4, lab.shape[0] * 4), Image.NEAREST)
    big.save(paths["l.png"])
    crs = parse_crs(ds.meta["aoi"].get("crs_wkt") or ds.meta["aoi"]["crs"])
    lon, lat = to_wgs84(crs).transform(float(row.x) + 8.0, float(row.y) - 6.0)

    def dms(a: float) -> tuple[float, float, float]:
        d = int(a)
        m = int((a - d) * 60)
        return (float(d), float(m), ((a - d) * 60 - m) * 60)

    exif = Image.Exif()
    exif[0x8769] = {0xA405: 31}
    exif[0x8825] = {1: "N", 2: dms(lat), 3: "E", 4: dms(lon), 31: 20.0}
    Image.new("RGB", big.size, (128, 128, 128)).save(paths["p.jpg"], exif=exif)
    return paths


def _one(capsys, argv: list) -> tuple[int, dict | str]:
    capsys.readouterr()
    rc = cli([str(a) for a in argv])
    cap = capsys.readouterr()
    if rc == 0:
        return rc, json.loads(cap.out.strip().splitlines()[-1])
    err = cap.err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("citygeo: error:"), err
    return rc, err[0]


@pytest.mark.parametrize("kind", ["aoi", "index"])
def test_every_query_form_answers_on_every_map(maps, kind, tmp_path, capsys):
    """The one-localizer rule: masks, a label map, a photo (its EXIF fix the prior), searched camera unknowns,
    query datasets (lean, photo-like label maps) and a PHOTOS folder, over both maps, through one path."""
    m, q = maps[kind]
    p = _files(q, tmp_path, kind)
    forms = {
        "masks": ["--edges", p["e.png"], "--faces", p["f.png"]],
        "masks+unknowns": ["--edges", p["e.png"], "--faces", p["f.png"], "--roll", "--fov-range", "50:70", "--height"],
        "labels": ["--labels", p["l.png"], "--label-set", "cityscapes-train"],
        "photo": ["--labels", p["l.png"], "--label-set", "cityscapes-train", "--photo", p["p.jpg"]],
    }
    got = {}
    for name, args in forms.items():
        rc, ans = _one(capsys, ["locate", m, *args])
        assert rc == 0, (name, ans)
        assert set(ans) >= JSON_KEYS, (name, set(JSON_KEYS) - set(ans))
        assert ans["crs"] == "EPSG:25833" and 52.4 < ans["lat"] < 52.6
        assert isinstance(ans["localized"], bool) and (ans["localized"] or ans["reason"])
        assert (ans["network"] is not None) == (kind == "aoi")
        got[name] = ans
    assert got["photo"]["prior"]["source"] == "exif" and got["photo"]["prior"]["radius_m"] == 20.0
    assert got["labels"]["prior"] is None and got["photo"]["image"]["fov_source"] == "exif"
    assert got["masks+unknowns"]["pred_roll_deg"] is not None and 50 <= got["masks+unknowns"]["fov_deg"] <= 70
    rc, ans = _one(capsys, ["locate", m, *forms["photo"], "--no-prior"])
    assert rc == 0 and ans["prior"] is None
    # query datasets: lean, and photo-like label maps made over this map (corrupt --recipe photo-like)
    pl = tmp_path / "PL"
    assert cli(["corrupt", q, "-o", pl, "--recipe", "photo-like", "--label-set", "cityscapes"]) == 0
    tables = {}
    for name, ds in (("lean", q), ("labels", pl)):
        out = tmp_path / f"L_{name}"
        assert cli(["locate", m, ds, "-o", out, "--limit", "3", "--no-prior", "-q"]) == 0
        t = gpd.read_parquet(out / "predictions.parquet")
        assert len(t) == 3 and {"x", "y", "pred_x", "pred_y", "confidence", "localized", "reason", "miss"} <= set(t)
        mt = json.loads((out / "metrics.json").read_text())
        assert mt["ms_per_query"] > 0 and set(mt["recall_at"]) == {"recall@1", "recall@5", "recall@25", "recall@100"}
        assert sum(mt["misses"].values()) == int((t["xy_err_m"] >= 5).sum())
        tables[name] = t
    assert set(tables["labels"]["form"]) == {"labels"} and set(tables["lean"]["form"]) == {"lean"}
    # a PHOTOS folder: a label map with its photo, an unreadable image, a photo without its segmentation
    ph = tmp_path / "photos"
    ph.mkdir()
    (ph / "a.png").write_bytes(p["l.png"].read_bytes())
    (ph / "a.jpg").write_bytes(p["p.jpg"].read_bytes())
    (ph / "b.png").write_bytes(b"not a png")
    (ph / "c.jpg").write_bytes(p["p.jpg"].read_bytes())
    out = tmp_path / "P"
    assert cli(["locate", m, ph, "-o", out, "--label-set", "cityscapes-train", "-q"]) == 0
    t = gpd.read_parquet(out / "predictions.parquet").set_index("view")
    assert list(t.index) == ["a.png", "b.png", "c.jpg"]
    assert np.isfinite(t.loc["a.png", "pred_x"]) and t.loc["a.png", "prior_source"] == "exif"
    assert not np.isfinite(t.loc["b.png", "pred_x"]) and "b.png" in t.loc["b.png", "reason"]
    assert "label map" in t.loc["c.jpg", "reason"]


def test_the_same_columns_for_both_maps(maps, tmp_path):
    """One prediction schema: an index's table and a run's differ only by the truth columns their query
    tables hold and the index's gps_* columns."""
    cols = {}
    for kind in ("aoi", "index"):
        m, q = maps[kind]
        out = tmp_path / kind
        assert cli(["locate", m, q, "-o", out, "--limit", "2", "--no-prior", "-q"]) == 0
        cols[kind] = set(pd.read_parquet(out / "predictions.parquet").columns)
    assert cols["index"] - cols["aoi"] <= {"gps_x", "gps_y", "gps_radius_m", "gps_lat", "gps_lon"}
    assert cols["aoi"] - cols["index"] <= {"z", "roll_deg", "fov_deg"}


@pytest.mark.parametrize("flag", [["--seeds", "2"], ["--refine", "none"], ["--split", "test"], ["--device", "cuda"]])
def test_a_run_flag_over_an_index_is_refused_in_one_line(maps, flag, capsys):
    idx, q = maps["index"]
    rc, err = _one(capsys, ["locate", idx, q, "-o", maps["root"] / "never", *flag])
    assert rc == 2 and flag[0] in err and str(idx) in err
    assert not (maps["root"] / "never").exists()


def test_an_empty_prior_disc_gives_a_full_row(maps, tmp_path):
    """Regression: a prior disc holding no index view crashed ``locate INDEX QUERIES`` after all its work (a
    5-value row in a 7-column table). Now that query's row has every column and says why."""
    from scipy.spatial import cKDTree

    from render.store import open_dataset

    idx, q = maps["index"]
    views = pd.read_parquet(idx / "database" / "views.parquet")[["x", "y"]].to_numpy()
    meta = json.loads((idx / "index.json").read_text())
    x0, y0, x1, y1 = meta["extent"]["bbox"]
    gx, gy = np.meshgrid(np.linspace(x0, x1, 101), np.linspace(y0, y1, 51))
    pts = np.column_stack([gx.ravel(), gy.ravel()])
    d, _ = cKDTree(views).query(pts)
    slack = meta["grid"]["step"] / np.sqrt(2)
    far = int(np.argmax(d))
    assert d[far] > slack + 1.0  # a place in the area no view sees (inside a building block)
    radius = float(d[far] - slack) / 2
    qq = tmp_path / "Q"
    import shutil

    shutil.copytree(q, qq)
    t = pd.read_parquet(qq / "poses.parquet")
    first = t.index[t.valid][0]
    t.loc[first, ["gps_x", "gps_y", "gps_radius_m"]] = [pts[far, 0], pts[far, 1], radius]
    t.to_parquet(qq / "poses.parquet")
    out = tmp_path / "L"
    assert cli(["locate", idx, qq, "-o", out, "--limit", "4", "-q"]) == 0
    p = gpd.read_parquet(out / "predictions.parquet")
    row = p[p.view == int(open_dataset(qq).poses.loc[first, "view"])].iloc[0]
    assert not np.isfinite(row.pred_x) and not row.localized and "no index view inside the prior" in row.reason
    assert row.prior_used and p.drop(columns="geometry").columns.equals(p.drop(columns="geometry").columns)
    assert np.isfinite(p[p.view != row.view].pred_x).all()


def test_index_figure_and_gpkg(maps, tmp_path, capsys):
    """Regression: the index figure crashed (a 7-value pose into a 5-column camera). ``--plot`` and
    ``--format gpkg`` work over an index as over a run."""
    idx, q = maps["index"]
    out = tmp_path / "L"
    assert cli(["locate", idx, q, "-o", out, "--limit", "2", "--plot", "--format", "gpkg", "-q"]) == 0
    assert (out / "locate.png").stat().st_size > 10_000 and (out / "predictions.gpkg").is_file()
    from locate.index.citywide import CityLocalizer
    from locate.index.run import query_images
    from locate.plots import citywide_figure
    from render.store import open_dataset

    loc = CityLocalizer(idx)
    qt, e, f = query_images(open_dataset(q), 1)
    a = loc.localize(e, f, None)[0]
    png = citywide_figure(loc, e[0], f[0], a, tmp_path / "c.png", truth=qt[["x", "y", "yaw_deg"]].iloc[0].to_numpy())
    assert png.stat().st_size > 10_000


def test_answers_are_saved_as_they_go_and_resumed(maps, tmp_path):
    """A kill loses only the part in flight; a rerun with the same flags resumes after the parts written; a rerun
    with other flags starts over."""
    idx, q = maps["index"]
    out = tmp_path / "L"
    marker = tmp_path / "killed"
    code = ("import sys; sys.path.insert(0, 'tests'); from helpers.processes import KillOnce; "
            "from locate.api import open_map; from locate.run import locate_dataset; "
            f"locate_dataset(open_map({str(idx)!r}), {str(q)!r}, {str(out)!r}, limit=6, no_prior=True, part_size=2, "
            f"on_part=KillOnce({str(marker)!r}))")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=600)
    assert r.returncode == -9 and marker.exists(), r.stderr[-2000:]
    prog = json.loads((out / "progress.json").read_text())
    assert prog["state"] == "in_progress" and len(list((out / "parts").glob("part-*.parquet"))) == 1
    assert not (out / "predictions.parquet").exists()
    from locate.api import open_map
    from locate.run import locate_dataset

    m = open_map(idx)
    res = locate_dataset(m, q, out, limit=6, no_prior=True, part_size=2)
    assert res["metrics"]["resumed"] == 2 and res["metrics"]["n"] == 6 and len(res["located"]) == 4
    assert json.loads((out / "progress.json").read_text())["state"] == "complete" and not (out / "parts").exists()
    assert len(pd.read_parquet(out / "predictions.parquet")) == 6
    res = locate_dataset(m, q, out, limit=4, no_prior=True, part_size=2)  # other flags: over again
    assert res["metrics"]["resumed"] == 0 and len(pd.read_parquet(out / "predictions.parquet")) == 4
    (tmp_path / "mine").mkdir()
    (tmp_path / "mine" / "notes.txt").write_text("mine")
    from citygeo.errors import CityGeoError

    with pytest.raises(CityGeoError, match="not a locate output"):
        locate_dataset(m, q, tmp_path / "mine", limit=2)


# -- the candidate interface and the answer-side rules, without a scene -----------------------------------------


class _FakeRefiner:
    def __init__(self, pose: list[float], score: float) -> None:
        self.pose, self.s = np.array(pose, float), score

    def localize(self, edges, faces, seeds, unknown=None, sky=None):
        from locate.search import Answer

        return Answer(self.pose.copy(), self.s, 10, 0.0, np.asarray(seeds))


class _FakeMap:
    """A map whose candidates are given and whose search always ends at one pose."""

    def __init__(self, cands, pose, score) -> None:
        from locate.confidence import Calibration
        from locate.engine import LocateConfig

        self.locate_config = LocateConfig(verify=False, refine=1)
        self.camera_height, self.step = 1.7, 5.0
        self.cands, self.ref, self.cal = cands, _FakeRefiner(pose, score), Calibration(threshold=0.5)

    def candidates(self, query, prior, k):
        return self.cands

    def candidates_many(self, queries, priors, k):
        return [self.cands for _ in queries]

    def refiner(self, tile, query):
        return self.ref

    def tile_of(self, x, y):
        return np.zeros(np.shape(x), np.int64)

    def calibration_for(self, form):
        return self.cal


def _query():
    from locate.engine import Query
    from render.camera import Camera

    return Query(np.zeros((30, 40), np.uint8), np.zeros((30, 40), np.uint8), Camera(40, 30, 60.0))


def test_a_prior_bounds_the_answer_and_no_candidates_is_a_reason():
    from locate.candidates import Candidates
    from locate.engine import locate_query
    from locate.priors import Prior

    c = Candidates.of(np.array([[0.0, 0.0, 0.0, 0.0]]), None, "test")
    m = _FakeMap(c, [40.0, 0.0, 0.0, 0.0, 1.7, 0.0, 60.0], 0.99)
    r = locate_query(m, _query())
    assert r.localized and r.reason is None  # a high score, no prior
    r = locate_query(m, _query(), Prior(0.0, 0.0, 30.0))
    assert not r.localized and "outside the prior's disc" in r.reason  # 10 m outside a 30 m disc
    r = locate_query(m, _query(), Prior(0.0, 0.0, 36.0))
    assert r.localized  # 4 m outside: within the slack
    m.area_bbox = (30.0, -100.0, 300.0, 100.0)
    r = locate_query(m, _query(), Prior(0.0, 0.0, 36.0))
    assert not r.localized and "only grazes" in r.reason  # a sliver of the disc inside the map's area
    m.area_bbox = (-100.0, -100.0, 300.0, 100.0)
    assert locate_query(m, _query(), Prior(0.0, 0.0, 36.0)).localized
    m.cands = Candidates.empty("no index view inside the prior's disc")
    r = locate_query(m, _query(), Prior(0.0, 0.0, 5.0))
    assert not r.found and not r.localized and r.reason.startswith("no index view") and len(r.pose) == 7


def test_channels_fuse_by_reciprocal_rank_and_misses_name_their_stage():
    from locate.candidates import Candidates, fuse, recall_at, truth_rank
    from locate.engine import Result, miss_stage

    a = Candidates.of(np.array([[0, 0, 0, 0], [50, 0, 0, 0], [100, 0, 0, 0]], float), None, "descriptor")
    b = Candidates.of(np.array([[100.3, 0, 2, 0], [200, 0, 0, 0]], float), None, "skyline")
    f = fuse([a, b], 10)
    assert len(f) == 4 and list(f.poses[0, :2]) == [100.0, 0.0]  # in both lists: first
    assert f.channels() == {"descriptor": 3, "skyline": 1} and fuse([a], 2).source.tolist() == ["descriptor"] * 2
    assert truth_rank(f.poses, 201.0, 0.0) == 4 and truth_rank(f.poses, 0.0, 300.0) is None
    assert recall_at([1, 4, None], (1, 5)) == {"recall@1": 1 / 3, "recall@5": 2 / 3}
    r = Result(np.array([50.0, 0, 0, 0, 1.7, 0, 60]), 0.9, 0, {}, candidates=f,
               refined_from=np.array([[50.0, 0, 0, 0, 1.7, 0, 60]]))
    assert miss_stage(r, 50.5, 0.0) is None
    assert miss_stage(r, 0.0, 300.0) == "not_in_candidates"
    assert miss_stage(r, 0.5, 0.0) == "cut_before_refinement"
    r.refined_from = np.array([[1.0, 0, 0, 0, 1.7, 0, 60]])
    assert miss_stage(r, 0.5, 0.0) == "refined_wrong"


@pytest.mark.parametrize("kind", ["aoi", "index"])
def test_the_front_door_api(maps, kind, tmp_path):
    """``locate.open_map``: a map of either kind, queries from paths or bytes, a Located as JSON and as one
    geodata row, the answer rendered, the footprints in WGS84, a prior from lat/lon checked against the area."""
    import locate
    from citygeo.errors import CityGeoError

    m_dir, q = maps[kind]
    p = _files(q, tmp_path, kind)
    m = locate.open_map(m_dir)
    assert m.kind == kind and m.crs.to_epsg() == 25833 and m.camera.width == SIZE[0]
    x0, y0, x1, y1 = m.extent_xy
    assert x0 < x1 and y0 < y1
    fp = m.footprints_wgs84()
    assert fp.crs.to_epsg() == 4326 and len(fp) > 0
    query = m.query_from_files(labels=p["l.png"].read_bytes(), label_set="cityscapes-train",
                               photo=p["p.jpg"].read_bytes())
    assert query.form == "photo" and query.prior is not None and query.prior_source == "exif"
    a = m.locate(query)
    j = a.as_json()
    assert set(j) >= JSON_KEYS and j["prior"]["source"] == "exif" and json.dumps(j)
    row = a.to_frame()
    assert len(row) == 1 and row.crs.to_epsg() == 25833 and row.geometry.iloc[0].x == pytest.approx(j["x"])
    img = m.render(a)
    assert img["faces"].shape == (SIZE[1], SIZE[0]) and img["faces"].any()
    lat, lon = j["lat"], j["lon"]
    b = m.locate(m.query_from_files(edges=p["e.png"], faces=p["f.png"]), m.prior_from_latlon(lat, lon, 25.0))
    assert b.prior["source"] == "given" and b.prior["radius_m"] == 25.0
    with pytest.raises(CityGeoError, match="outside"):
        m.prior_from_latlon(0.0, 0.0, 10.0)
