"""Render and compare, refinement and ``citygeo locate`` on the real Berlin sample with a tiny network."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pandas as pd
import pytest
from helpers.bundles import berlin_bundle, city_scene

from citygeo.bundle import read_bundle
from pipeline.cli import main as cli

SIZE = (40, 30)


@pytest.fixture(scope="module")
def aoi(tmp_path_factory):
    return berlin_bundle(tmp_path_factory)


@pytest.fixture(scope="module")
def scene(aoi):
    return city_scene(aoi)


@pytest.fixture(scope="module")
def trained(aoi, tmp_path_factory):
    """A grid dataset at 40x30, a network trained 2 epochs on it, and a rendered off-grid query set."""
    from learn.train import train_run
    from render.run import render_aoi

    root = tmp_path_factory.mktemp("locate")
    render_aoi(aoi, root / "grid", image_size_px=SIZE, progress=False)
    train_run({"dataset": str(root / "grid"), "run_dir": str(root / "run"), "task": "C", "input": "edges+faces",
           "arch": "resnet18-w0.25", "epochs": 2, "batch_size": 32, "lr": 3e-3, "orientation": "circle",
           "orientation_weight": 3.0, "progress": False, "monitor_views": 0, "threads": 1})
    assert cli(["queries", str(aoi), "-o", str(root / "q.parquet"), "--n", "10", "--seed", "4"]) == 0
    assert cli(["render", str(aoi), "--poses", str(root / "q.parquet"), "-o", str(root / "queries"),
                "--size", f"{SIZE[0]}x{SIZE[1]}", "--quiet"]) == 0
    return root


def test_scorer_matches_numpy_reference(aoi, scene):
    from render.camera import Camera
    from render.compare import HypothesisScorer, camera_inputs, score_numpy

    b = read_bundle(aoi)
    sc = HypothesisScorer(scene, Camera(*SIZE, 60.0))
    truth = np.array([[b.origin[0] + 20.0, b.origin[1] + 20.0, 30.0, 6.0, 1.7]])
    o, r = camera_inputs(truth, b.origin)
    qe, qf = sc.render(o, r)
    rng = np.random.default_rng(0)
    hyp = truth + rng.normal(0, 1, (64, 5)) * [2.0, 2.0, 6.0, 2.0, 0.0]
    hyp[0] = truth[0]
    o, r = camera_inputs(hyp, b.origin)
    e, f = sc.render(o, r)
    for exact in (False, True):
        q = sc.prepare(qe[0], qf[0], exact=exact)
        got = sc.score(q, o, r)
        ref = score_numpy(e, f, qe[0], qf[0], exact=exact)
        assert np.allclose(got.score, ref.score, atol=1e-6) and np.allclose(got.edge_f, ref.edge_f, atol=1e-6)
        assert got.score[0] == pytest.approx(1.0) and (got.score[1:] < 1.0).all()
    # farther hypotheses score lower on average
    d = np.hypot(hyp[:, 0] - truth[0, 0], hyp[:, 1] - truth[0, 1])
    s = sc.score(sc.prepare(qe[0], qf[0]), o, r).score
    assert s[d < 1.5].mean() > s[d > 3].mean()


def test_refinement_returns_near_the_truth(aoi, tmp_path):
    from citygeo.queries import free_space_poses
    from locate.search import Refiner, SearchConfig
    from render.camera import Camera
    from render.compare import camera_inputs

    b = read_bundle(aoi)
    ref = Refiner(b, Camera(*SIZE, 60.0), config=SearchConfig(coarse_factor=1, coarse_xy=2.0, coarse_yaw=5.0,
                                                          coarse_pitch=(0.0,), keep=2))
    truth = free_space_poses(b, 6, seed=11)[["x", "y", "yaw_deg", "pitch_deg", "z"]].to_numpy()
    rng = np.random.default_rng(1)
    before, after = [], []
    for t in truth:
        o, r = camera_inputs(t[None], b.origin)
        e, f = ref.scorer(1).render(o, r)
        seed = t[:4] + rng.normal(0, 1, 4) * [1.5, 1.5, 4.0, 1.5]
        ans = ref.localize(e[0], f[0], seed[None])
        before.append(np.hypot(*(seed[:2] - t[:2])))
        after.append(np.hypot(*(ans.pose[:2] - t[:2])))
        assert ans.score > 0.9 and ans.hypotheses > 0
    assert np.median(after) < 0.6 * np.median(before) and np.median(after) < 1.0


def test_locate_dataset_and_outputs(trained, capsys):
    out = trained / "out"
    assert cli(["locate", str(trained / "run"), str(trained / "queries"), "-o", str(out), "--seeds", "2",
                "--quiet"]) == 0
    from locate.measures import METRIC_KEYS
    from locate.run import PRED_COLUMNS

    pred = pd.read_parquet(out / "predictions.parquet")
    assert tuple(pred.columns) == tuple(c for c in PRED_COLUMNS if c in pred.columns) and len(pred) >= 1
    assert set(PRED_COLUMNS) - set(pred.columns) <= {"roll_deg", "fov_deg"}  # the table has no roll, fov columns
    m = json.loads((out / "metrics.json").read_text())
    assert set(METRIC_KEYS) <= set(m) and set(METRIC_KEYS) <= set(m["network"])
    assert m["n"] == len(pred) and (pred["ms"] > 0).all() and np.isfinite(pred["score"]).all()
    err = np.hypot(pred.pred_x - pred.x, pred.pred_y - pred.y)
    prior = np.hypot(pred.network_x - pred.x, pred.network_y - pred.y)
    assert err.mean() < prior.mean()  # refinement beats a 2-epoch network
    assert m["within_5m"] >= m["network"]["within_5m"]
    # the figure the demo report shows: query, best hypothesis, score landscape
    from locate.plots import figure_from_outputs

    png = figure_from_outputs(json.loads((trained / "run" / "config.json").read_text())["aoi_dir"],
                              trained / "queries", out, trained / "fig.png")
    assert png.stat().st_size > 10_000
    # the network alone: prior and answer agree
    assert cli(["locate", str(trained / "run"), str(trained / "queries"), "-o", str(trained / "none"),
                "--refine", "none", "--quiet"]) == 0
    p0 = pd.read_parquet(trained / "none" / "predictions.parquet")
    assert np.allclose(p0.pred_x, p0.network_x) and np.allclose(p0.network_x, pred.network_x)


def test_locate_grid_split_has_paper_metrics(trained):
    from locate.run import localize_dataset

    m = localize_dataset(trained / "run", trained / "grid", None, split="test", limit=2, seeds=1)["metrics"]
    for key in ("D<1_2d", "D<3_2d", "D<1_4d", "D<3_4d"):
        assert key in m and key in m["network"]
    assert m["split"] == "test" and m["n"] == 2


def test_locate_one_query_from_files(trained, tmp_path, capsys):
    from PIL import Image

    from render.store import open_dataset

    ds = open_dataset(trained / "queries")
    v = int(ds.poses[ds.poses.valid].view.iloc[0])
    Image.fromarray(ds.read("edges", [v])[0] * 255).save(tmp_path / "e.png")
    Image.fromarray(ds.read("faces", [v])[0] * 255).save(tmp_path / "f.png")
    capsys.readouterr()
    assert cli(["locate", str(trained / "run"), "--edges", str(tmp_path / "e.png"), "--faces",
                str(tmp_path / "f.png"), "--seeds", "2"]) == 0
    ans = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert {"x", "y", "lat", "lon", "heading_deg", "yaw_deg", "pitch_deg", "score"} <= set(ans)
    assert 52.4 < ans["lat"] < 52.6 and 13.3 < ans["lon"] < 13.5
    assert ans["heading_deg"] == pytest.approx((90 - ans["yaw_deg"]) % 360)
    assert ans["crs"] == "EPSG:25833"  # the CRS of x, y, named
    assert {"x", "y", "lat", "lon", "heading_deg"} <= set(ans["network"]) and 52.4 < ans["network"]["lat"] < 52.6
    assert ans["prior"] is None  # no prior given: the network's answer is no prior
    assert ans["image"]["fit"] == "none" and ans["image"]["fov_deg"] == pytest.approx(60.0)
    # any size and mode: an RGB mask at 4x the size is binarized and brought to the run's size
    big = np.kron(ds.read("faces", [v])[0], np.ones((4, 4), np.uint8)) * 255
    Image.fromarray(np.stack([big, big, big], -1)).save(tmp_path / "f_rgb.png")
    capsys.readouterr()
    assert cli(["locate", str(trained / "run"), "--edges", str(tmp_path / "e.png"), "--faces",
                str(tmp_path / "f_rgb.png"), "--seeds", "2"]) == 0
    ans2 = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert ans2["image"]["source_size"] == [SIZE[0] * 4, SIZE[1] * 4] and np.hypot(
        ans2["x"] - ans["x"], ans2["y"] - ans["y"]) < 0.01  # the same masks once fitted: the same answer
    # a channel the run was not trained on
    Image.fromarray(np.zeros((SIZE[1], SIZE[0]), np.uint16)).save(tmp_path / "d.png")
    for extra, what in ((["--edges", str(tmp_path / "e.png"), "--faces", str(tmp_path / "f.png"), "--depth",
                          str(tmp_path / "d.png")], "not on depth"),
                        (["--edges", str(tmp_path / "e.png"), "--faces", str(tmp_path / "f.png"), "--fov-range",
                          "5:50"], "10 < A < B < 120"),
                        (["--labels", str(tmp_path / "f.png"), "--label-set", "voc"], "unknown label set")):
        assert cli(["locate", str(trained / "run"), *extra]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and err[0].startswith("citygeo: error:") and what in err[0], err


def test_locate_bad_inputs(trained, tmp_path, capsys):
    from helpers.datasets import make_dataset

    def fails(args: list[str], what: str, out=None) -> None:
        capsys.readouterr()
        assert cli(["locate", *args]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and err[0].startswith("citygeo: error:") and what in err[0], err
        if out is not None:
            assert not (out / "metrics.json").exists() and not (out / "predictions.parquet").exists()

    run, queries = str(trained / "run"), str(trained / "queries")
    other = make_dataset(tmp_path / "other", width=SIZE[0], height=SIZE[1])  # another AOI
    fails([run, str(other), "-o", str(tmp_path / "o1")], "another AOI", tmp_path / "o1")
    bare = tmp_path / "bare"
    bare.mkdir()
    shutil.copy(trained / "run" / "config.json", bare / "config.json")
    fails([str(bare), queries, "-o", str(tmp_path / "o2")], "checkpoint", tmp_path / "o2")
    empty = make_dataset(tmp_path / "empty", width=SIZE[0], height=SIZE[1], all_invalid=True)
    ds_meta = json.loads((trained / "queries" / "render.json").read_text())
    meta = json.loads((empty / "render.json").read_text())
    meta["aoi"] = ds_meta["aoi"]
    (empty / "render.json").write_text(json.dumps(meta))
    fails([run, str(empty), "-o", str(tmp_path / "o3")], "no valid query views", tmp_path / "o3")
    nan = tmp_path / "nanq"
    shutil.copytree(trained / "queries", nan)
    t = pd.read_parquet(nan / "poses.parquet")
    t.loc[t.index[t.valid][0], "x"] = np.nan
    t.to_parquet(nan / "poses.parquet")
    fails([run, str(nan), "-o", str(tmp_path / "o4")], "non-finite", tmp_path / "o4")
    fails([run, queries], "-o OUT", None)


def _geo(path, epsg=25833):
    """A GeoParquet / GeoPackage file read by geopandas, checked to hold points in its CRS."""
    import geopandas as gpd

    g = gpd.read_parquet(path) if path.suffix == ".parquet" else gpd.read_file(path, engine="pyogrio")
    assert g.crs is not None and g.crs.to_epsg() == epsg, path
    assert (g.geometry.geom_type == "Point").all() and len(g) > 0, path
    return g


def test_predictions_are_geodata_and_gpkg_opens(trained, tmp_path):
    """eval's and locate's predictions.parquet: GeoParquet with points at the answers in the AOI's CRS, lat/lon
    and headings; --format gpkg writes a GeoPackage beside each that pyogrio opens; the export names its CRS."""
    import geopandas as gpd
    import pyogrio
    import shapely
    from pyproj import CRS, Transformer

    to_ll = Transformer.from_crs("EPSG:25833", "EPSG:4326", always_xy=True)
    run = trained / "run"
    assert cli(["eval", str(run), "--format", "gpkg", "--quiet"]) == 0
    out = tmp_path / "located"
    assert cli(["locate", str(run), str(trained / "queries"), "-o", str(out), "--refine", "none", "--format", "gpkg",
                "--quiet"]) == 0
    for folder in (run, out):
        g = _geo(folder / "predictions.parquet")
        assert np.allclose(g.geometry.x, g["pred_x"]) and np.allclose(g.geometry.y, g["pred_y"])
        for p in ("", "pred_"):
            lon, lat = to_ll.transform(g[f"{p}x"].to_numpy(), g[f"{p}y"].to_numpy())
            assert np.allclose(g[f"{p}lat"], lat) and np.allclose(g[f"{p}lon"], lon)
            assert np.allclose(g[f"{p}heading_deg"], (90 - g[f"{p}yaw_deg"]) % 360)
        assert 52.4 < g["lat"].mean() < 52.6 and 13.3 < g["lon"].mean() < 13.5
        gp = _geo(folder / "predictions.gpkg")
        assert [n for n, _ in pyogrio.list_layers(folder / "predictions.gpkg")] == ["answers", "view_cones"]
        assert len(gp) == len(g) and np.allclose(gp["pred_lat"], g["pred_lat"])
        cones = gpd.read_file(folder / "predictions.gpkg", layer="view_cones", engine="pyogrio")
        assert cones.crs.to_epsg() == 25833 and len(cones) == len(g) and cones.geom_type.eq("Polygon").all()
        apex = gpd.GeoSeries(shapely.points(g["pred_x"], g["pred_y"]), index=cones.index, crs=cones.crs)
        assert np.allclose(cones.distance(apex), 0) and np.allclose(cones.hausdorff_distance(apex), 50, atol=0.01)
        assert np.allclose(cones.area, np.pi * 50**2 * cones["fov_deg"] / 360, rtol=0.02)
    assert "network_lat" in _geo(out / "predictions.parquet").columns
    # the export config holds the CRS of the decoded x, y
    assert cli(["export", str(run), "-o", str(tmp_path / "exp")]) == 0
    cfg = json.loads((tmp_path / "exp" / "config.json").read_text())
    assert cfg["crs"] == "EPSG:25833" and CRS.from_json_dict(cfg["crs_projjson"]).to_epsg() == 25833


def test_pose_tables_as_gpkg(aoi, trained, tmp_path):
    """queries, render (a pose table and a grid) and corrupt write GeoPackages beside their pose tables."""
    q = tmp_path / "q.parquet"
    assert cli(["queries", str(aoi), "-o", str(q), "--n", "4", "--seed", "1", "--format", "gpkg"]) == 0
    assert len(_geo(tmp_path / "q.gpkg")) == 4
    assert cli(["render", str(aoi), "--poses", str(q), "-o", str(tmp_path / "ds"), "--size", "20x15", "--quiet",
                "--format", "gpkg"]) == 0
    g = _geo(tmp_path / "ds" / "poses.gpkg")
    assert len(g) == 4 and "heading_deg" in g.columns
    assert cli(["corrupt", str(tmp_path / "ds"), "-o", str(tmp_path / "bad"), "--edge-drop", "0.2",
                "--format", "gpkg"]) == 0
    assert len(_geo(tmp_path / "bad" / "poses.gpkg")) == 4
    # a rerun into the same dataset is still ours (the GeoPackage is one of its files)
    assert cli(["render", str(aoi), "--poses", str(q), "-o", str(tmp_path / "ds"), "--size", "20x15", "--quiet",
                "--no-resume"]) == 0
    assert not (tmp_path / "ds" / "poses.gpkg").exists()  # --no-resume starts over: no stale copy


def test_one_camera_reader(trained, tmp_path):
    """The query camera is a Camera, read from a dataset in one place; the localizer refuses a tuple."""
    from citygeo.errors import CityGeoError
    from citygeo.settings import DEFAULT_FOV_DEG
    from learn.runs import read_config
    from locate.localizer import Localizer, run_camera
    from render.camera import Camera
    from render.store import dataset_camera, open_dataset

    meta = json.loads((trained / "queries" / "render.json").read_text())
    cam = dataset_camera(open_dataset(trained / "queries"))
    assert cam == Camera(meta["width"], meta["height"], meta["fov_deg"]) and cam.width == SIZE[0]
    assert run_camera(read_config(trained / "run")) == dataset_camera(open_dataset(trained / "grid"))
    old = tmp_path / "old"  # a dataset that names no field of view: the one default
    shutil.copytree(trained / "queries", old)
    (old / "render.json").write_text(json.dumps({k: v for k, v in meta.items() if k != "fov_deg"}))
    assert dataset_camera(open_dataset(old)).fov_deg == DEFAULT_FOV_DEG == Camera().fov_deg
    (old / "render.json").write_text(json.dumps({**meta, "width": 1}))
    with pytest.raises(CityGeoError, match="render.json: no valid camera"):
        dataset_camera(open_dataset(old))
    with pytest.raises(TypeError, match="Camera"):
        Localizer(trained / "run", camera=(SIZE[0], SIZE[1], 60.0))
    loc = Localizer(trained / "run", camera=Camera(SIZE[0], SIZE[1], 50.0), refine="none")
    assert loc.camera.fov_deg == 50.0 and loc.search.scorer(1).camera == loc.camera


def test_locate_seeds_zero_and_search_presets(trained):
    """``--seeds 0`` refines the network's answer alone; ``--search`` offers the table's presets."""
    import argparse

    from locate.cli import add_locate_arguments
    from locate.search import SEARCH_PRESETS

    parser = argparse.ArgumentParser()
    add_locate_arguments(parser)
    assert "--search {" + ",".join(SEARCH_PRESETS) + "}" in parser.format_usage().replace("\n", " ").replace("  ", "")
    out = trained / "seeds0"
    assert cli(["locate", str(trained / "run"), str(trained / "queries"), "-o", str(out), "--seeds", "0",
                "--search", "fast", "--limit", "2", "--quiet"]) == 0
    m = json.loads((out / "metrics.json").read_text())
    assert m["search"]["seeds"] == 0 and m["search"]["keep"] == SEARCH_PRESETS["fast"]["keep"] and m["n"] == 2
    assert cli(["locate", str(trained / "run"), str(trained / "queries"), "-o", str(out), "--seeds", "-1"]) == 2


def test_locate_plot_dataset_and_single_query(trained, tmp_path, capsys):
    """``--plot`` draws the localization figure for a dataset (OUT/locate.png, the query of median error) and for
    one query from image files; ``--format pdf`` picks its format; ``--json`` prints the metrics on stdout."""
    from PIL import Image

    from render.store import open_dataset

    run, queries = str(trained / "run"), str(trained / "queries")
    out = tmp_path / "located"
    capsys.readouterr()
    assert cli(["locate", run, queries, "-o", str(out), "--limit", "3", "--seeds", "1", "--search", "fast",
                "--plot", "--json", "--format", "gpkg", "--quiet"]) == 0
    cap = capsys.readouterr()
    res = json.loads(cap.out)
    assert res["figure"] == str(out / "locate.png") and (out / "locate.png").stat().st_size > 10_000
    assert res["metrics"]["n"] == 3 and res["gpkg"] == str(out / "predictions.gpkg") and cap.err == ""
    assert cli(["locate", run, queries, "-o", str(out), "--limit", "2", "--refine", "none", "--format", "pdf"]) == 0
    cap = capsys.readouterr()
    assert cap.out == "" and "locate: wrote" in cap.err and str(out / "locate.pdf") in cap.err
    assert (out / "locate.pdf").read_bytes()[:5] == b"%PDF-" and not (out / "locate.png").exists()
    ds = open_dataset(trained / "queries")
    v = int(ds.poses[ds.poses.valid].view.iloc[0])
    Image.fromarray(ds.read("edges", [v])[0] * 255).save(tmp_path / "e.png")
    Image.fromarray(ds.read("faces", [v])[0] * 255).save(tmp_path / "f.png")
    assert cli(["locate", run, "--edges", str(tmp_path / "e.png"), "--faces", str(tmp_path / "f.png"), "--seeds",
                "1", "--search", "fast", "--plot"]) == 0
    ans = json.loads(capsys.readouterr().out)
    assert ans["figure"] == str(tmp_path / "e_located.png") and (tmp_path / "e_located.png").stat().st_size > 10_000
    assert cli(["locate", run, "--edges", str(tmp_path / "e.png"), "--faces", str(tmp_path / "f.png"),
                "--refine", "none", "--plot", str(tmp_path / "one.svg")]) == 0
    assert json.loads(capsys.readouterr().out)["figure"] == str(tmp_path / "one.svg")
    assert (tmp_path / "one.svg").read_text().lstrip().startswith("<?xml")


def test_locate_figure_draws_every_marker_it_lists(trained, tmp_path, monkeypatch):
    """A marker beyond the landscape is an arrow at the panel's edge with its distance in the legend; the panel
    grows to show markers nearby; no legend entry without a drawn mark inside the panel."""
    import matplotlib.text

    from citygeo.figures import save_figure
    from locate import plots
    from locate.search import Refiner
    from render.store import dataset_camera, open_dataset

    figs = []

    def keep(fig, out, **kw):
        figs.append(fig)
        return save_figure(fig, out, **kw)

    monkeypatch.setattr(plots, "save_figure", keep)
    ds = open_dataset(trained / "queries")
    v = int(ds.poses[ds.poses.valid].view.iloc[0])
    row = ds.poses.set_index("view").loc[v]
    truth = np.array([row.x, row.y, row.yaw_deg, row.pitch_deg], float)
    refiner = Refiner(read_bundle(json.loads((trained / "run" / "config.json").read_text())["aoi_dir"]),
                      dataset_camera(ds))
    e, f = ds.read("edges", [v])[0], ds.read("faces", [v])[0]
    near, far = truth + [8.0, 0.0, 0.0, 0.0], truth + [-40.0, 30.0, 0.0, 0.0]
    plots.locate_figure(refiner, e, f, near, tmp_path / "a.png", truth=truth, prior=far)
    ax = figs[-1].axes[2]
    lim = ax.get_xlim()[1]
    assert 8.0 < lim < 12.0  # grown to show the answer 8 m away, not towards the prior 50 m away
    labels = [t.get_text() for t in ax.get_legend().get_texts()]
    assert labels[0] == "truth" and labels[1] == "network: 50.0 m away (arrow)" and labels[2] == "answer"
    for line in ax.get_lines():  # every listed marker lies inside the panel
        x, y = line.get_xdata()[0], line.get_ydata()[0]
        assert abs(x) <= lim and abs(y) <= lim, line.get_label()
    arrows = [a for a in ax.texts if isinstance(a, matplotlib.text.Annotation)]
    assert len(arrows) == 1
    hx, hy = arrows[0].xy  # the arrow's head sits at the edge, on the way to the far prior
    assert max(abs(hx), abs(hy)) > 0.9 * lim and hx < 0 < hy and np.isclose(hy / hx, 30.0 / -40.0)
