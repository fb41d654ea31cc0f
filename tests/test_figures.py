"""Figures fit for a paper: sequential share maps with a legend, the right task in the title, plain log ticks,
a readable contact sheet with gaps and a depth colour bar, and png / pdf / svg output."""

from __future__ import annotations

import types

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
import pytest
from helpers.bundles import berlin_bundle

from citygeo.errors import CityGeoError
from citygeo.figures import BUILDING_FACE, figure_path, plain_log_ticks
from learn import evaluate, plots
from learn.train import TrainConfig, train_run
from pipeline.cli import main as cli
from render.run import render_aoi

MAGIC = {"png": b"\x89PNG", "pdf": b"%PDF", "svg": b"<?xml"}


@pytest.fixture(scope="module")
def study_like(tmp_path_factory):
    """A real dataset of the Berlin sample and two 1-epoch runs (true poses for A/C, shuffled for B)."""
    from pipeline.study import runner as study

    root = tmp_path_factory.mktemp("figs")
    aoi = berlin_bundle(tmp_path_factory)
    ds = root / "ds"
    render_aoi(aoi, ds, image_size_px=(48, 36), split="all", progress=False)
    runs = {}
    for kind, task in (("true", "C"), ("shuffled", "B")):
        runs[kind] = root / kind
        train_run(TrainConfig(dataset=str(ds), run_dir=str(runs[kind]), task=task, input="edges+faces", epochs=1,
                             batch_size=64, progress=False, monitor_views=32, arch="resnet18-w0.25"))
    log = study.Log(quiet=True)
    for t in ("A", "C"):
        study.ensure_eval(runs["true"], t, log)
    return types.SimpleNamespace(aoi=aoi, ds=ds, runs=runs, log=log)


@pytest.fixture
def captured(monkeypatch):
    """Figures saved while the test runs, kept for inspection (and still written)."""
    from matplotlib.figure import Figure

    figs = []
    real = Figure.savefig

    def keep(self, *args, **kw):
        figs.append(self)
        return real(self, *args, **kw)

    monkeypatch.setattr(Figure, "savefig", keep)
    yield figs
    for f in figs:
        plt.close(f)


def test_figure_path_rules(tmp_path):
    assert figure_path(tmp_path / "a") == tmp_path / "a.png"
    assert figure_path(tmp_path / "a", "pdf") == tmp_path / "a.pdf"
    assert figure_path(tmp_path / "a.svg") == tmp_path / "a.svg"
    with pytest.raises(CityGeoError, match="disagree"):
        figure_path(tmp_path / "a.png", "pdf")
    with pytest.raises(CityGeoError, match="cannot draw a .jpg"):
        figure_path(tmp_path / "a.jpg")


def tick_labels(ax):
    ax.figure.canvas.draw()
    return [t.get_text() for t in ax.yaxis.get_ticklabels(which="both") if t.get_text()]


def test_plain_log_ticks():
    fig, ax = plt.subplots()
    ax.plot([1, 2, 3], [1.4, 2.2, 2.9])
    ax.set_yscale("log")
    assert any("times" in t or "^" in t for t in tick_labels(ax))  # matplotlib's default: 2×10^0
    plain_log_ticks(ax.yaxis)
    labels = tick_labels(ax)
    assert labels and not any("times" in t or "^" in t or "$" in t for t in labels)
    assert "2" in labels
    plt.close(fig)


def test_learning_curves_have_plain_log_ticks(captured, tmp_path):
    hist = [{"epoch": e, "train_loss": 2.9 / e ** 0.5, "val_loss": 3.1 / e ** 0.4, "best_epoch": e} for e in (1, 2, 3)]
    plots.learning_curves(hist, tmp_path / "c.png")
    labels = tick_labels(captured[0].axes[0])
    assert labels and not any("times" in t or "^" in t or "$" in t for t in labels)


def test_distinctiveness_map_task_title_sequential_colours_and_legend(study_like, captured, tmp_path):
    evaluate.make_map(study_like.runs["true"], tmp_path / "a.png", split="train", aoi_dir=study_like.aoi)
    evaluate.make_map(study_like.runs["true"], tmp_path / "c.png", split="test", aoi_dir=study_like.aoi)
    evaluate.make_map(study_like.runs["shuffled"], tmp_path / "b.png", aoi_dir=study_like.aoi)
    titles = [f.axes[0].get_title() for f in captured]
    assert titles[0].startswith("task A") and "task C" not in titles[0]  # a task-C run's training views
    assert titles[1].startswith("task C") and titles[2].startswith("task B")
    ax = captured[0].axes[0]
    cmap = ax.images[0].get_cmap()
    lum = cmap(np.linspace(0, 1, 32))[:, :3] @ [0.2126, 0.7152, 0.0722]
    assert np.all(np.diff(lum) > 0), cmap.name  # sequential: lighter with the share (a diverging map is not)
    legend = [t.get_text() for t in ax.get_legend().get_texts()]
    assert any("building" in t for t in legend) and any("no valid view" in t for t in legend)
    assert any("outside" in t for t in legend)
    no_view = next(p for p in ax.patches if p.get_hatch())
    assert not np.allclose(no_view.get_facecolor(), ax.get_facecolor())  # no-view differs from outside


@pytest.mark.parametrize("fmt", ["pdf", "svg"])
def test_map_and_sheet_write_pdf_and_svg(study_like, tmp_path, fmt):
    assert cli(["map", str(study_like.runs["true"]), "-o", str(tmp_path / "map"), "--format", fmt,
                "--aoi", str(study_like.aoi)]) == 0
    assert cli(["sheet", str(study_like.ds), "-o", str(tmp_path / "sheet"), "--format", fmt, "--n", "4"]) == 0
    for name in ("map", "sheet"):
        assert (tmp_path / f"{name}.{fmt}").read_bytes()[:5].startswith(MAGIC[fmt]), name
    assert cli(["sheet", str(study_like.ds), "-o", str(tmp_path / "x.png"), "--format", fmt]) == 2


def test_contact_sheet_text_gaps_and_depth_colour_bar(study_like, captured, tmp_path):
    from render.sheet import contact_sheet

    contact_sheet(study_like.ds, tmp_path / "s.png", n=8)
    fig = captured[0]
    views = fig.subfigs[0].subfigs
    sizes = [sf._suptitle.get_fontsize() for sf in views if sf._suptitle is not None]
    assert len(sizes) == 8 and min(sizes) >= 9
    assert all(t.get_fontsize() >= 8 for ax in fig.get_axes() for t in [ax.xaxis.label] if t.get_text())
    # gaps: between two views of a row much wider than between the images of one view
    fig.canvas.draw()
    # rows by whole pixels: views of one row differ in y0 by float noise (1e-12 px) that depends on their
    # captions, so sorting by the exact y0 picked "the second view" at random among the row's views
    boxes = sorted(([ax.get_window_extent() for ax in v.axes] for v in views if v.axes),
                   key=lambda b: (-round(b[0].y0), b[0].x0))
    first, second = boxes[0], boxes[1]  # the first two views of the top row, side by side
    assert abs(first[0].y0 - second[0].y0) < 1
    inner = first[1].x0 - first[0].x1
    between = second[0].x0 - first[2].x1
    assert between > 2 * inner > 0
    bars = [ax for ax in fig.get_axes() if "depth" in ax.xaxis.label.get_text() and "[m]" in ax.xaxis.label.get_text()]
    assert len(bars) == 1
    labels = [t.get_text() for t in bars[0].get_xticklabels()]
    assert "0" in labels and any("sky" in t for t in labels)


@pytest.mark.parametrize("fmt", ["svg"])
def test_demo_figures_in_another_format(study_like, tmp_path, fmt):
    import json

    from pipeline.demo import figures
    from render.store import open_dataset

    ds = open_dataset(study_like.ds)
    aoi_meta = json.loads((study_like.aoi / "aoi.json").read_text())
    res = types.SimpleNamespace(
        datasets=[types.SimpleNamespace(dataset_dir=study_like.ds, aoi_dir=study_like.aoi, aoi=aoi_meta)],
        rows=[{"runs": {k: str(v) for k, v in study_like.runs.items()}}])
    figs = figures(res, tmp_path / "figures", study_like.log, fmt)
    assert len(figs) == 7 and ds.meta["views"] > 0
    for name, path in figs.items():
        assert path.suffix == f".{fmt}" and path.read_bytes()[:5] == MAGIC[fmt], name


def _building_colours(ax):
    """Face colours of the footprint collections on a map axis."""
    from matplotlib.collections import PatchCollection

    return {tuple(np.round(c, 3)) for coll in ax.collections if isinstance(coll, PatchCollection)
            for c in coll.get_facecolor()}


def test_buildings_one_colour_and_labels_above_them(study_like, captured, tmp_path):
    """The sampling map and the distinctiveness map draw buildings alike, and the cell labels sit above them on
    opaque boxes."""
    import geopandas as gpd
    import pandas as pd
    from matplotlib.colors import to_rgba

    from citygeo.bundle import read_bundle
    from citygeo.plots import sampling_map

    bundle = read_bundle(study_like.aoi)
    sampling_map(gpd.read_parquet(study_like.aoi / "buildings.parquet"), pd.DataFrame(bundle.poses()), bundle.meta,
                 tmp_path / "s.png")
    evaluate.make_map(study_like.runs["true"], tmp_path / "m.png", split="train", aoi_dir=study_like.aoi)
    sampling_ax, map_ax = captured[0].axes[0], captured[1].axes[0]
    want = {tuple(np.round(to_rgba(BUILDING_FACE), 3))}
    assert _building_colours(sampling_ax) == want and _building_colours(map_ax) == want
    labels = [t for t in map_ax.texts if "\n" in t.get_text()]
    assert labels
    top_building = max(c.get_zorder() for c in map_ax.collections)
    assert all(t.get_zorder() > top_building and t.get_bbox_patch().get_alpha() >= 0.85 for t in labels)


def test_loss_axis_says_what_it_plots(captured, tmp_path):
    hist = [{"epoch": e, "train_loss": 2.0 / e, "val_loss": 2.2 / e, "best_epoch": e} for e in (1, 2)]
    plots.learning_curves(hist, tmp_path / "c.png")
    label = captured[0].axes[0].get_ylabel()
    assert "no unit" in label and "AOI sides" in label and "orientation" in label


def test_sheet_captions_use_the_maps_frame(study_like, captured, tmp_path):
    """A view's x, y on the sheet are the model-CRS coordinates of the maps' axes (found on the map as is)."""
    import re

    from render.sheet import contact_sheet
    from render.store import open_dataset

    contact_sheet(study_like.ds, tmp_path / "s.png", n=4)
    fig = captured[0]
    poses = open_dataset(study_like.ds).poses.set_index("pose")
    for sf in fig.subfigs[0].subfigs:
        if sf._suptitle is None:
            continue
        m = re.search(r"pose (\d+)\s+x (\d+)\s+y (\d+)", sf._suptitle.get_text())
        row = poses.loc[int(m.group(1))]
        assert (int(m.group(2)), int(m.group(3))) == (round(row["x"]), round(row["y"]))
        assert row["x"] > 300_000 and row["y"] > 5_000_000  # EPSG:25833, not metres from the corner
    footer = " ".join(t.get_text() for t in fig.subfigs[1].texts)
    assert "EPSG:25833" in footer and "maps" in footer


@pytest.mark.parametrize("fmt", ["pdf", "svg"])
def test_aoi_plot_format(berlin_sample, tmp_path, fmt):
    out = tmp_path / "a"
    argv = ["aoi", str(berlin_sample), "-o", str(out), "--center-xy", "391490,5817850", "--size", "20",
            "--preset", "demo", "--yaw-step", "90", "--pitch", "0", "--plot", "--format", fmt]
    assert cli(argv) == 0
    assert (out / f"sampling_map.{fmt}").read_bytes()[:5].startswith(MAGIC[fmt])
    assert not (out / "sampling_map.png").exists()
    # a rebuild into the same bundle with another format is its own file, not a foreign one
    assert cli([*argv[:-1], "png"]) == 0 and (out / "sampling_map.png").is_file()


def test_aoi_format_gpkg_beside_a_figure_format(berlin_sample, tmp_path, capsys):
    import geopandas as gpd
    from helpers.cli import fails

    out = tmp_path / "a"
    argv = ["aoi", str(berlin_sample), "-o", str(out), "--center-xy", "391490,5817850", "--size", "20",
            "--preset", "demo", "--yaw-step", "90", "--pitch", "0"]
    assert cli([*argv, "--format", "svg", "--format", "gpkg"]) == 0
    assert (out / "sampling_map.svg").is_file()
    for name in ("poses", "buildings"):
        g, ref = gpd.read_file(out / f"{name}.gpkg", engine="pyogrio"), gpd.read_parquet(out / f"{name}.parquet")
        assert g.crs.to_epsg() == 25833 and len(g) == len(ref) > 0
    capsys.readouterr()  # the bundle's summary (stderr)
    fails(capsys, [*argv, "--format", "pdf", "--format", "svg"], "the sampling map is one file")
