"""``citygeo index`` and localization over an index: a tiny two-tile index of the Berlin sample, built once."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import geopandas as gpd
import numpy as np
import pandas as pd
import pytest
from conftest import TINY_INDEX_FLAGS
from helpers.cli import fails

from citygeo.errors import CityGeoError
from citygeo.index_meta import IndexTiles, read_index
from locate.confidence import choose_threshold, fit
from pipeline.cli import main as cli

pytestmark = pytest.mark.timeout(900)  # the module fixture builds an index (minutes on a loaded machine)

FLAGS = TINY_INDEX_FLAGS


@pytest.fixture(scope="module")
def index(tiny_index) -> Path:
    return tiny_index  # the session's (conftest.py): built once for every test file that needs an index


@pytest.fixture(scope="module")
def queries(index, tmp_path_factory) -> Path:
    d = tmp_path_factory.mktemp("queries")
    assert cli(["queries", index, "-o", d / "q.parquet", "--n", "24", "--seed", "5", "--gps-error", "20"]) == 0
    assert cli(["render", index, "--poses", d / "q.parquet", "-o", d / "Q", "-q"]) == 0
    return d


def test_index_json_two_tiles(index):
    meta = read_index(index)
    assert meta["complete"] and meta["format"] == "citygeo-index"
    assert meta["crs"] == "EPSG:25833" and "PROJCRS" in meta["crs_wkt"]
    assert meta["extent"]["bbox"] == [391400.0, 5817800.0, 391500.0, 5817850.0]
    w, s, e, n = meta["extent"]["bbox_wgs84"]
    assert 13.39 < w < e < 13.41 and 52.49 < s < n < 52.51
    assert [t["name"] for t in meta["tiles"]] == ["tile_0_0", "tile_1_0"]
    assert meta["camera"] == {"width": 40, "height": 30, "fov_deg": 60.0}
    assert meta["views"]["width"] == 20 and meta["views"]["height"] == 15
    assert set(meta["stages"]) == {"area", "tiles", "views", "skyline", "descriptor", "database", "photo",
                                   "calibration"}
    assert all(v["seconds"] >= 0 for v in meta["stages"].values())
    assert meta["peak_memory_mb"] > 0 and meta["build_seconds"] > 0
    c = meta["counts"]
    assert c["tiles"] == 2 and 0 < c["descriptors"] == c["valid_views"] <= c["views"]
    conf = meta["confidence"]
    assert conf["fitted"] and 0 <= conf["threshold"] <= 1 and conf["calibration_views"] > 0
    views = pd.read_parquet(index / "database" / "views.parquet")
    assert set(views["tile"]) == {"tile_0_0", "tile_1_0"}  # views in both tiles
    for table in ("database/views.parquet", "calibration/answers.parquet"):  # GeoParquet with the CRS
        g = gpd.read_parquet(index / table)
        assert g.crs.to_epsg() == 25833 and g.geometry.geom_type.dropna().eq("Point").all(), table
    xy = views[["x", "y"]].to_numpy()
    assert (xy[:, 0] >= 391400).all() and (xy[:, 0] <= 391500).all() and (xy[:, 1] <= 5817850).all()  # clipped


def test_skyline_panoramas_find_held_out_views(index):
    from learn import skyline as sk
    from render.store import open_dataset

    sky, pos = sk.load_skyline(index / "skyline")
    assert np.load(index / "skyline" / "panoramas.npy").dtype == np.float16
    views = pd.read_parquet(index / "database" / "views.parquet")
    assert len(sky) == len(pos) >= len(views[["x", "y"]].drop_duplicates())  # every position with a valid view
    ds = open_dataset(index / "calibration" / "clean")
    p = ds.poses[ds.poses["view"] >= 0].sort_values("view")
    faces = ds.read("faces", p["view"].to_numpy())
    rb, ru = sk.column_tops(faces)
    hyps = sk.hypotheses([60.0], [0.0, 3.0, 6.0, 9.0])
    hits = yaw_ok = 0
    for i, row in enumerate(p.itertuples()):
        m = sky.match([sk.query_skyline(rb[i], ru[i], faces.shape[1], h) for h in hyps], k=5)
        near = np.hypot(*(sky.xy[m.order] - [row.x, row.y]).T) < 7.5  # the 10 m grid's nearest positions
        hits += bool(near.any())
        if near.any():
            yaw_ok += abs((m.yaw_deg[np.argmax(near)] - row.yaw_deg + 180) % 360 - 180) < 10
    assert hits >= 0.5 * len(p) and yaw_ok >= 0.8 * hits


def test_index_candidates_fuse_every_channel(index, queries):
    from locate.index.citywide import CityLocalizer
    from locate.index.run import query_images
    from locate.priors import Prior
    from render.store import open_dataset

    loc = CityLocalizer(index)
    assert loc.channels.names == ("descriptor", "photo", "skyline")
    q, e, f = query_images(open_dataset(queries / "Q"), 6)
    qs = [loc.lean_query(e[i], f[i]) for i in range(len(q))]
    fused = loc.candidates_many(qs, [None] * len(qs), 32)
    assert all(len(c) for c in fused)
    assert {"descriptor", "photo", "skyline"} <= set().union(*[set(c.source) for c in fused])
    labels = loc.candidates_many([loc.lean_query(e[0], f[0], "labels")], [None], 32)[0]
    assert len(labels) and "descriptor" not in set(labels.source)  # a label map has no facet edges
    sky = loc.channels.channels[2]
    p = Prior(float(q["x"].iloc[0]), float(q["y"].iloc[0]), 15.0)
    c = sky(qs[0], p, 32)
    assert len(c) > 0 and (np.hypot(c.poses[:, 0] - p.x, c.poses[:, 1] - p.y) <= 15 + 10 / np.sqrt(2) + 1e-6).all()
    assert (c.tile >= 0).all() and np.all((c.poses[:, 2] >= 0) & (c.poses[:, 2] < 360))


def test_coarse_to_fine_scores_every_retrieved_place(index, queries):
    from locate.engine import coarse_verify, locate_query
    from locate.index.citywide import CityLocalizer, config_with
    from locate.index.run import query_images
    from render.store import open_dataset

    loc = CityLocalizer(index)
    fine = loc.with_config(config_with(loc.config, coarse=64, candidates=12))
    q, e, f = query_images(open_dataset(queries / "Q"), 6)
    near = 0
    for i in range(len(q)):
        query = fine.lean_query(e[i], f[i])
        cands = fine.candidates(query, None, 64)
        top, n_hyp = coarse_verify(fine, query, cands, 12, 60.0)
        assert n_hyp == 3 * len(cands) and len(top) == min(12, len(cands))  # every retrieved place scored
        assert np.all(np.diff(top.scores) <= 0)
        d = np.hypot(top.poses[:, None, 0] - cands.poses[None, :, 0], top.poses[:, None, 1] - cands.poses[None, :, 1])
        assert (d.min(axis=1) < 1e-9).all()  # kept places are retrieved ones (their yaw may turn)
        r = locate_query(fine, query, None, candidates=cands)
        near += np.hypot(r.pose[0] - q["x"].iloc[i], r.pose[1] - q["y"].iloc[i]) < 5
    assert near >= 0.5 * len(q)


def test_rerun_is_a_no_op(index, capsys):
    before = (index / "index.json").read_text()
    assert cli(["index", "citygeo/samples/berlin_lod2_3910_5817.gml.gz", "-o", index, *FLAGS]) == 0
    assert (index / "index.json").read_text() == before


def test_queries_over_the_index(index, queries):
    t = gpd.read_parquet(queries / "q.parquet")
    assert len(t) == 24 and str(t.crs.to_epsg()) == "25833"
    assert ((t.x >= 391400) & (t.x <= 391500) & (t.y >= 5817800) & (t.y <= 5817850)).all()
    assert set(t["tile"]) <= {"tile_0_0", "tile_1_0"}
    d = np.hypot(t.gps_x - t.x, t.gps_y - t.y)
    assert (d <= 20).all() and d.max() > 5 and (t.gps_radius_m == 20).all()
    tiles = IndexTiles(read_index(index))
    inside = [tiles.bundle(int(i)).buildings() for i in range(2)]
    for b in inside:  # none on a footprint
        assert not b.geometry.intersects(gpd.points_from_xy(t.x, t.y).union_all()).any()


def test_render_over_the_index_keeps_columns_and_order(index, queries):
    from render.store import open_dataset

    ds = open_dataset(queries / "Q")
    p = ds.poses
    assert list(p["pose"]) == list(range(24))  # the table's order
    assert {"gps_x", "gps_y", "gps_radius_m", "tile"} <= set(p.columns)
    rendered = p[p.view >= 0]
    assert list(rendered.view) == list(range(len(rendered)))
    assert ds.meta["aoi"]["index"]["id"] == read_index(index)["id"]
    assert ds.meta["width"] == 40 and ds.meta["height"] == 30


def test_a_pose_near_the_tile_border_renders_the_same_in_both_tiles(index):
    """The margins make a view from either side of a border complete in both tiles' scenes."""
    from render.compare import HypothesisScorer, camera_inputs
    from render.scene import CityScene
    from render.variant import setup_variant

    tiles = IndexTiles(read_index(index))
    setup_variant(None)
    pose = np.array([[391449.0, 5817826.0, 10.0, 6.0, 1.7]])  # 1 m left of the border at x = 391450, facing it
    assert tiles.tile_of(pose[:, 0], pose[:, 1])[0] == 0
    from render.camera import Camera

    imgs = []
    for i in (0, 1):
        b = tiles.bundle(i)
        scorer = HypothesisScorer(CityScene(b.mesh()), Camera(40, 30, 60.0))
        o, r = camera_inputs(pose, b.origin, 0.0)
        imgs.append(scorer.render(o, r))
    assert imgs[0][1].sum() > 50  # it sees buildings
    assert (imgs[0][1] == imgs[1][1]).mean() > 0.99 and (imgs[0][0] == imgs[1][0]).mean() > 0.98


def test_locate_over_the_index(index, queries, tmp_path):
    out = tmp_path / "L"
    assert cli(["locate", index, queries / "Q", "-o", out, "--no-prior", "-q"]) == 0
    pred = gpd.read_parquet(out / "predictions.parquet")
    assert pred.crs.to_epsg() == 25833 and (pred.geometry.x == pred.pred_x).all()
    for c in ("pred_lat", "pred_lon", "pred_heading_deg", "confidence", "localized", "gps_x", "gps_y",
              "gps_radius_m"):
        assert c in pred.columns
    assert pred["confidence"].between(0, 1).all() and pred["localized"].dtype == bool
    assert not pred["prior_used"].any()
    m = json.loads((out / "metrics.json").read_text())
    assert 0 <= m["localized_share"] <= 1 and m["n"] == len(pred)
    assert m["precision_5m"] is None or 0 <= m["precision_5m"] <= 1
    assert m["within_5m"] >= 0.5  # a tiny index: most views found
    assert set(m["recall_at"]) == {"recall@1", "recall@5", "recall@25", "recall@100"}
    assert m["cpu_ms_per_query"] > 0 and m["hypotheses_per_query"] > 0 and len(m["camera"]) == 3  # the contract keys
    assert sum(m["misses"].values()) == int((pred["xy_err_m"] >= 5).sum())
    h = np.asarray(pred.pred_heading_deg)
    assert np.allclose(h, (90 - pred.pred_yaw_deg) % 360)


def test_priors_from_columns_and_the_disc(index, queries):
    from locate.index.citywide import CityLocalizer
    from locate.run import localize_index_dataset

    loc = CityLocalizer(index)
    res = localize_index_dataset(index, queries / "Q", localizer=loc)
    pred = res["predictions"]
    assert pred["prior_used"].all() and (pred["prior_source"] == "gps columns").all()
    for a in res["located"]:  # every candidate came from the disc (radius 20 m, half a grid diagonal of slack)
        r = a.result
        d = np.hypot(r.candidates.poses[:, 0] - r.prior.x, r.candidates.poses[:, 1] - r.prior.y)
        assert (d <= 20 + 10 / np.sqrt(2) + 1e-6).all()
        assert r.localized is False or np.hypot(r.pose[0] - r.prior.x, r.pose[1] - r.prior.y) <= 20 + 5
    assert res["metrics"]["within_5m"] >= 0.5


def test_single_query_png_over_the_index(index, queries, capsys, tmp_path):
    from PIL import Image

    from render.store import open_dataset

    ds = open_dataset(queries / "Q")
    p = ds.poses[ds.poses.valid].iloc[0]
    v = np.array([int(p.view)])
    Image.fromarray(ds.read("edges", v)[0] * 255).save(tmp_path / "e.png")
    Image.fromarray(ds.read("faces", v)[0] * 255).save(tmp_path / "f.png")
    capsys.readouterr()
    assert cli(["locate", index, "--edges", tmp_path / "e.png", "--faces", tmp_path / "f.png",
                "--prior-xy", f"{p.x + 5},{p.y}", "--radius", "15", "-q"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["crs"] == "EPSG:25833" and 0 <= out["confidence"] <= 1 and isinstance(out["localized"], bool)
    assert out["prior"]["radius_m"] == 15 and out["prior"]["source"] == "given"
    assert np.hypot(out["x"] - p.x, out["y"] - p.y) < 20


def test_bad_input_is_one_clear_error(index, queries, capsys, tmp_path):
    q = queries / "Q"
    fails(capsys, ["locate", index, q, "-o", tmp_path / "a", "--prior-xy", "0,0"], "outside the index's area")
    fails(capsys, ["locate", index, q, "-o", tmp_path / "b", "--prior-xy", "391450,5817825", "--radius", "0"],
          "--radius 0", "more than 0 m")
    fails(capsys, ["locate", index, q, "-o", tmp_path / "c", "--radius", "-5"], "more than 0 m")
    fails(capsys, ["locate", index, q, "-o", tmp_path / "d", "--heading-tol", "10"], "--prior-heading")
    # an index of another CRS: the queries' frame says EPSG:4326
    other = tmp_path / "Q4326"
    shutil.copytree(q, other)
    meta = json.loads((other / "render.json").read_text())
    meta["aoi"]["index"] = {"id": "other"}
    meta["aoi"]["crs"], meta["aoi"]["crs_wkt"] = "EPSG:3857", None
    (other / "render.json").write_text(json.dumps(meta))
    fails(capsys, ["locate", index, other, "-o", tmp_path / "e"], "WGS 84 / Pseudo-Mercator", "render the queries")
    # a missing tile
    broken = tmp_path / "broken"
    shutil.copytree(index, broken, ignore=shutil.ignore_patterns("views", "calibration"))
    shutil.rmtree(broken / "tiles" / "tile_1_0")
    fails(capsys, ["locate", broken, q, "-o", tmp_path / "f"], "tile tile_1_0 is missing")
    fails(capsys, ["queries", broken, "-o", tmp_path / "q.parquet", "--n", "3"], "tile tile_1_0 is missing")
    # the output folder: never a user's folder or an input
    mine = tmp_path / "mine"
    mine.mkdir()
    (mine / "notes.txt").write_text("keep")
    fails(capsys, ["locate", index, q, "-o", mine], "not a locate output")
    fails(capsys, ["index", "citygeo/samples/berlin_lod2_3910_5817.gml.gz", "-o", mine, *FLAGS], "not a citygeo index")
    assert (mine / "notes.txt").read_text() == "keep"
    fails(capsys, ["render", index, "-o", tmp_path / "g"], "--poses")


def test_calibration_threshold_reaches_the_precision():
    rng = np.random.default_rng(0)
    n = 400
    correct = rng.random(n) < 0.8
    score = np.where(correct, rng.normal(0.95, 0.03, n), rng.normal(0.85, 0.05, n))
    x = np.column_stack([score, rng.normal(0, 0.05, n), rng.normal(0, 0.05, n), rng.random(n)])
    cal = fit(x, correct)
    conf = cal.predict(x)
    assert ((conf >= 0) & (conf <= 1)).all()
    loc = conf >= cal.threshold
    assert correct[loc].mean() >= 0.97 and loc.mean() > 0.3
    assert cal.report["precision_5m"] == pytest.approx(correct[loc].mean())
    assert np.corrcoef(conf, score)[0, 1] > 0.5  # confidence grows with the score
    # the threshold rule itself
    t = choose_threshold(np.array([0.9, 0.8, 0.7, 0.6]), np.array([True, True, False, True]), 0.97)
    assert t == 0.8


def test_calibration_fit_is_the_penalized_maximum_likelihood():
    """scikit-learn's fit is the minimum of the documented objective: no step of the weights lowers it."""
    from locate.confidence import penalized_nll

    rng = np.random.default_rng(1)
    x = rng.normal(size=(200, 4))
    correct = rng.random(200) < 1 / (1 + np.exp(-(x @ [1.5, -1.0, 0.5, 0.0] + 0.3)))
    cal = fit(x, correct)
    z = (x - np.asarray(cal.mean)) / np.asarray(cal.scale)
    w, y = np.asarray(cal.weights), correct.astype(float)
    best = penalized_nll(w, z, y)
    for i in range(len(w)):
        for d in (-1e-3, 1e-3):
            assert penalized_nll(w + d * np.eye(len(w))[i], z, y) >= best - 1e-9
    assert cal.weights[1] > 1.0 and cal.weights[2] < -0.5  # the signs of the true model


def test_descriptor_training_resumes_after_a_kill(tmp_path):
    from learn.descriptor import DescriptorSpec
    from learn.descriptor_train import TrainSpec, TrainViews, train_descriptor

    rng = np.random.default_rng(0)
    n = 64
    cells = np.array([[i % 8, i // 8, 0, 0] for i in range(n)])
    views = TrainViews((rng.random((n, 15, 20)) < 0.1).astype(np.uint8), (rng.random((n, 15, 20)) < 0.5).astype(
        np.uint8), cells[:, 0] * 5.0, cells[:, 1] * 5.0, np.zeros(n), np.zeros(n), cells)
    spec = TrainSpec(steps=6, batch=16, groups=4, save_every=2, warmup=1)
    desc = DescriptorSpec(hw=(15, 20), dim=16)

    def kill(step: int) -> None:
        if step == 3:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        train_descriptor(views, tmp_path, desc, spec, on_step=kill)
    from learn.checkpoint import read_checkpoint_data

    assert read_checkpoint_data(tmp_path / "train_state.pt")["step"] == 2  # the last saved step
    _, rec = train_descriptor(views, tmp_path, desc, spec)
    assert rec["steps"] == 6 and [h["step"] for h in rec["history"]] == [2, 4, 6]
    _, fresh = train_descriptor(views, tmp_path / "fresh", desc, spec)
    assert fresh["history"][-1]["loss"] == pytest.approx(rec["history"][-1]["loss"], rel=1e-4)  # same batches


def test_index_build_resumes_after_a_kill(tmp_path, berlin_sample, monkeypatch):
    """A build stopped in its descriptor stage (after the training saved its state, as a kill would find it) keeps
    its tiles and views and finishes on the rerun. In-process: the training is stopped from its own step hook."""
    from dataclasses import replace

    from learn import descriptor_train

    real = descriptor_train.train_descriptor

    def stopped(views, out_dir, desc, spec, **kw):
        def stop(step: int) -> None:
            if step == 3:
                assert (Path(out_dir) / "train_state.pt").is_file()  # saved at step 2
                raise KeyboardInterrupt

        return real(views, out_dir, desc, replace(spec, save_every=2), **{**kw, "on_step": stop})

    out = tmp_path / "idx"
    flags = [a if a != "12" else "400" for a in FLAGS]  # a long training, stopped early in it
    monkeypatch.setattr(descriptor_train, "train_descriptor", stopped)
    assert cli(["index", berlin_sample, "-o", out, *flags]) == 130
    monkeypatch.setattr(descriptor_train, "train_descriptor", real)
    views_rec = json.loads((out / ".build" / "views.json").read_text())
    with pytest.raises(CityGeoError, match="did not finish"):
        read_index(out)
    shorter = [a if a != "12" else "20" for a in FLAGS]
    assert cli(["index", berlin_sample, "-o", out, *shorter]) == 0
    assert json.loads((out / ".build" / "views.json").read_text()) == views_rec  # not redone
    assert read_index(out)["complete"]
