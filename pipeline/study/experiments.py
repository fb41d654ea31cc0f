"""Comparisons beyond the paper: LoD1-from-OSM versus LoD2-from-CityGML, and transfer between AOIs.

**LoD swap** (:func:`lod_swap`). Two AOI bundles at the same centre, size and pose grid, one from OSM
footprints extruded to LoD1, one from the official CityGML LoD2 model, rendered with the same camera.
A network trained on one model's views is evaluated on the views of both models at the same poses: the
2x2 table (train model x test model) of task A (training-grid views) and task C (mid-point views).
Only poses valid in *both* models are evaluated (a camera inside an OSM building may stand in the street
of the CityGML one, a view with few edges in one may have enough in the other), and the 1nn reference
set is the training-grid poses valid in both, so every cell of the table measures the same poses; a
constant prediction (the mean common training pose) is the "learned nothing" row. ``lod_swap_views.png``
shows a few of the same poses rendered from both models.
With ``common_buildings`` (default) each model keeps only the buildings that the other model also has
(footprints overlapping by at least ``min_overlap`` of their area): an OSM extract usually covers far
more than a CityGML tile, and buildings present in one model only would otherwise decide the outcome.

**Transfer** (:func:`transfer`). Train on a source dataset (or take a finished run), then train on a
target dataset twice with the same settings and epochs: from scratch, and starting from the source
network (``init``). Their learning curves (validation loss and the task metrics per epoch, from each
run's ``metrics.jsonl``) go on one plot, ``transfer.png``, as in the paper's transfer figure.

Both reuse finished stages on a rerun: an AOI bundle whose ``aoi.json`` records the same settings, a
finished render (the render stage skips it), a run whose ``metrics.jsonl`` has all its epochs (an
unfinished run is resumed). A folder holding stages made with other settings is an error, never reused.
"""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Any

import numpy as np

from citygeo.aoi import aoi_from_city, load_sources
from citygeo.errors import CityGeoError
from citygeo.figures import plain_log_ticks, save_figure
from citygeo.io import sha256, write_json, write_text
from citygeo.settings import GridSpec
from learn import data, evaluate, train
from learn.data import select_views
from learn.evaluate import load_model
from learn.inference import predict
from learn.labels import LabelCodec
from learn.metrics import Grid, NearestGridPose, per_view, summarize
from learn.retrieval import interpolate
from learn.runs import read_config, read_history, run_finished
from learn.runtime import resolve_device
from learn.settings import resolve_training
from render.run import render_aoi
from render.store import open_dataset

MODELS = ("osm", "lod2")
MODEL_NAMES = {"osm": "LoD1 (OSM, extruded)", "lod2": "LoD2 (CityGML)"}
KEY_COLS = ["split", "ix", "iy", "iyaw", "ipitch"]
POSE_COLS = ("x", "y", "yaw_deg", "pitch_deg")
TRAIN_PRESET = "cpu-experiments"
"""The experiments' training preset where their ``train_settings`` name none (:mod:`learn.training_presets`)."""
TRAIN_DEFAULTS: dict[str, Any] = {"task": "A", "input": "edges+faces", "device": "auto", "progress": False}
"""What the experiments decide where their ``train_settings`` do not (a preset never does)."""
SHOWN = ("1nn", "3nn", "D<1_2d", "D<3_2d", "D<1_4d", "D<3_4d", "xy_err_median_m", "yaw_err_median_deg")


# -- shared stages --------------------------------------------------------------------------------------

def _settings(train_settings: dict[str, Any] | None) -> dict[str, Any]:
    """The training settings of an experiment (:func:`learn.settings.resolve_training`: ``train_settings``
    over their preset, else :data:`TRAIN_PRESET`)."""
    s = resolve_training({**TRAIN_DEFAULTS, **(train_settings or {})}, preset=TRAIN_PRESET)
    for key in ("dataset", "run_dir", "init", "resume"):
        s.pop(key, None)
    return s


def train_run(dataset: str | Path, run_dir: str | Path, settings: dict[str, Any], init: str | Path | None = None
              ) -> Path:
    """Train ``run_dir`` on ``dataset`` unless it is finished already (an unfinished one is resumed)."""
    run_dir = Path(run_dir)
    cfg_path = run_dir / "config.json"
    if cfg_path.is_file():  # a run made with other settings is never reused (nor resumed: train refuses)
        old = json.loads(cfg_path.read_text())
        want = {**{k: v for k, v in settings.items() if k in train.COMPARED}, "dataset": str(dataset)}
        differ = sorted(k for k, v in want.items() if v is not None and str(old.get(k)) != str(v))
        if init is not None and old.get("init") != str(init):
            differ.append("init")
        if differ:
            raise CityGeoError(f"{run_dir}: holds a run with other settings ({', '.join(differ)}); "
                               "choose another output folder")
    if not run_finished(run_dir, int(settings["epochs"])):
        cfg = {**settings, "dataset": str(dataset), "run_dir": str(run_dir), "resume": True}
        if init is not None:
            cfg["init"] = str(init)
        train.train_run(cfg)
    return run_dir


def predict_views(run_dir: str | Path, dataset: str | Path, views: np.ndarray, device: str = "auto"
                  ) -> dict[str, np.ndarray]:
    """The run's predicted poses for store rows ``views`` of any dataset with the run's input channels."""
    cfg = read_config(Path(run_dir))
    dev = resolve_device(device)
    ds = open_dataset(dataset)
    model, ckpt = load_model(Path(run_dir), None, dev)
    channels = tuple(ckpt["channels"])
    data.check_channels(ds, "+".join(channels))
    factor = data.reduction_factor(data.store_size(ds), (cfg["image_hw"][1], cfg["image_hw"][0]))
    images = data.LeanViews(ds, np.asarray(views, np.int64), None, channels, factor)
    out, _ = predict(model, images, dev)
    return LabelCodec(ckpt["aoi"]["origin"], ckpt["aoi"]["size"], ckpt["orientation"]).decode(out)


# -- LoD swap -------------------------------------------------------------------------------------------

def _common_buildings(a: Any, b: Any, min_overlap: float) -> tuple[np.ndarray, np.ndarray]:
    """Per-building keep masks of cities ``a`` and ``b``: footprints overlapping the other model's."""
    import shapely

    def keep(city: Any, other: Any) -> np.ndarray:
        fp = np.array([bl.footprint for bl in city.buildings], dtype=object)
        union = shapely.union_all(np.array([bl.footprint for bl in other.buildings], dtype=object))
        area = shapely.area(fp)
        inter = shapely.area(shapely.intersection(fp, union))
        return inter >= min_overlap * np.maximum(area, 1e-9)

    return keep(a, b), keep(b, a)


def _aoi_settings(center_xy: tuple[float, float], size: tuple[float, float], grid: Any, margin: float,
                  common: bool, min_overlap: float, sources: dict[str, list[Path]]) -> dict[str, Any]:
    return {"center_xy": [float(v) for v in center_xy], "size": [float(v) for v in size], "grid": grid.as_dict(),
            "margin": float(margin), "common_buildings": bool(common), "min_overlap": float(min_overlap),
            "sources": {m: [sha256(p) for p in ps] for m, ps in sources.items()}}


def _build_aois(sources: dict[str, list[Path]], out: Path, center_xy: tuple[float, float],
                size: tuple[float, float], grid: Any, margin: float, crs: str, common: bool, min_overlap: float,
                preset: str) -> dict[str, dict[str, Any]]:
    """The two AOI bundles ``out/aoi_<model>`` (reused; an error when they were built with other settings)."""
    want = _aoi_settings(center_xy, size, grid, margin, common, min_overlap, sources)
    metas: dict[str, dict[str, Any]] = {}
    for m in MODELS:
        path = out / f"aoi_{m}" / "aoi.json"
        if path.is_file():
            meta = json.loads(path.read_text())
            old = meta.get("lod_swap") or {}
            if old != want:
                diff = sorted(k for k in want if old.get(k) != want[k])
                raise CityGeoError(f"{out}: holds a LoD swap with other AOI settings ({', '.join(diff)}); "
                                   "choose another output folder")
            metas[m] = meta
    if len(metas) == len(MODELS):
        return metas
    cities = {m: load_sources(ps, crs) for m, ps in sources.items()}
    for m, c in cities.items():
        if not c.buildings:
            raise CityGeoError(f"no buildings in the {MODEL_NAMES[m]} sources")
    counts = {m: len(c.buildings) for m, c in cities.items()}
    if common:
        ka, kb = _common_buildings(cities["osm"], cities["lod2"], min_overlap)
        if not ka.any() or not kb.any():
            raise CityGeoError("the OSM and CityGML sources share no buildings; are they of the same place "
                               f"and read in one CRS ({crs})?")
        cities = {"osm": cities["osm"].select(ka), "lod2": cities["lod2"].select(kb)}
    origin = (center_xy[0] - size[0] / 2, center_xy[1] - size[1] / 2)
    for m, city in cities.items():
        extra = {"lod_swap": want, "lod_swap_buildings": {"loaded": counts[m], "kept": len(city.buildings)}}
        srcs = [{"path": str(p), "sha256": sha256(p)} for p in sources[m]]
        metas[m] = aoi_from_city(city, out / f"aoi_{m}", origin=origin, size=size, grid=grid, preset=preset,
                                 margin=margin, sources=srcs, plot=True, extra=extra, center=tuple(center_xy))
    return metas


def _common_views(datasets: dict[str, Any]) -> dict[str, Any]:
    """Poses valid and rendered in every model: a frame with each model's store row ``view_<model>``."""
    frames = []
    for m, ds in datasets.items():
        p = ds.poses
        ok = p["valid"].astype(bool) & (p["view"] >= 0)
        f = p.loc[ok, [*KEY_COLS, "pose", *POSE_COLS, "view"]].copy()
        f["split"] = f["split"].astype(str)
        frames.append(f.rename(columns={"view": f"view_{m}", "pose": f"pose_{m}"}).set_index(KEY_COLS))
    common = frames[0]
    for f in frames[1:]:
        common = common.join(f.drop(columns=list(POSE_COLS)), how="inner")
    return common.reset_index()


def lod_swap(osm_paths: list[str | Path], citygml_paths: list[str | Path], out_dir: str | Path, *,
             center_xy: tuple[float, float], size: tuple[float, float] = (60.0, 60.0),
             train_settings: dict[str, Any] | None = None, step: float = 10.0, yaw_step: float = 15.0,
             pitch: tuple[float, ...] = (0.0, 6.0, 12.0), image_size: tuple[int, int] = (80, 60),
             fov_deg: float | None = None, crs: str = "EPSG:25833", margin: float = 300.0,
             common_buildings: bool = True, min_overlap: float = 0.2, preset: str = "demo",
             progress: bool = False, figure_format: str = "png", localize: int = 0) -> dict[str, Any]:
    """Train on each city model, test on both (see the module doc); writes ``lod_swap.json`` / ``.md``.

    Returns ``{"table": {train_model: {test_model: {"A": metrics, "C": metrics}}}, "models": {...},
    "common": {"train": n, "test": n}, ...}`` with models ``osm`` and ``lod2``.
    """
    t0 = time.perf_counter()
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    sources = {"osm": [Path(p) for p in osm_paths], "lod2": [Path(p) for p in citygml_paths]}
    for m, ps in sources.items():
        if not ps:
            raise CityGeoError(f"no {MODEL_NAMES[m]} source files given")
    try:
        grid = GridSpec(step=float(step), yaw_step=float(yaw_step), pitch=tuple(float(p) for p in pitch))
    except ValueError as exc:
        raise CityGeoError(f"bad grid: {exc}") from None
    settings = _settings(train_settings)
    metas = _build_aois(sources, out, tuple(center_xy), tuple(size), grid, margin, crs, common_buildings,
                        min_overlap, preset)
    renders = {m: render_aoi(out / f"aoi_{m}", out / f"ds_{m}", image_size_px=tuple(image_size), fov_deg=fov_deg,
                         progress=progress) for m in MODELS}
    datasets = {m: open_dataset(out / f"ds_{m}") for m in MODELS}
    common = _common_views(datasets)
    n_train = int((common["split"] == "train").sum())
    if n_train < 2:
        raise CityGeoError(f"only {n_train} training poses are valid in both models; move the AOI (--center) to "
                           "where both have buildings (see the sampling maps in the aoi folders)")
    runs = {m: train_run(out / f"ds_{m}", out / f"run_{m}", settings) for m in MODELS}

    g = Grid.from_aoi(datasets["lod2"].meta["aoi"])
    tr = common[common["split"] == "train"]
    matcher = NearestGridPose(g, g.units(*(tr[c].to_numpy() for c in POSE_COLS)), tr["pose_lod2"].to_numpy())
    table: dict[str, dict[str, dict[str, Any]]] = {}
    for tm in MODELS:
        table[tm] = {}
        for em in MODELS:
            cell: dict[str, Any] = {}
            for task, split in (("A", "train"), ("C", "test")):
                sub = common[common["split"] == split]
                if len(sub) == 0:
                    continue
                pred = predict_views(runs[tm], out / f"ds_{em}", sub[f"view_{em}"].to_numpy(),
                                     settings.get("device", "auto"))
                true = {c: sub[c].to_numpy() for c in POSE_COLS}
                ids = sub["pose_lod2"].to_numpy() if split == "train" else None
                cell[task] = summarize(per_view(g, true, pred, matcher if ids is not None else None, ids))
            table[tm][em] = cell
    baseline = _constant_baseline(common, g, matcher)
    cross = None
    if localize:  # off-grid queries of one model located in the other model's run (pipeline.study.cross_model)
        from pipeline.study.cross_model import cross_model

        cross = cross_model({m: out / f"aoi_{m}" for m in MODELS}, {m: out / f"ds_{m}" for m in MODELS}, runs,
                            out / "cross_model", n=int(localize))
    pairs = pair_sheet(datasets, common, out / f"lod_swap_views.{figure_format}")
    result = {
        "table": table, "baseline": baseline, "views_png": str(pairs), "cross_model": cross,
        "models": {m: {"name": MODEL_NAMES[m], "aoi_dir": str(out / f"aoi_{m}"), "dataset": str(out / f"ds_{m}"),
                       "run_dir": str(runs[m]), "buildings": metas[m].get("lod_swap_buildings"),
                       "buildings_in_aoi": metas[m]["counts"].get("buildings_in_aoi"),
                       "triangles": metas[m]["counts"].get("triangles"),
                       "valid_train": int(((datasets[m].poses["split"].astype(str) == "train")
                                           & datasets[m].poses["valid"].astype(bool)).sum()),
                       "valid_test": int(((datasets[m].poses["split"].astype(str) == "test")
                                          & datasets[m].poses["valid"].astype(bool)).sum()),
                       "views_rendered": renders[m].get("views")} for m in MODELS},
        "common": {"train": n_train, "test": int((common["split"] == "test").sum())},
        "poses": {"train": int((datasets["lod2"].poses["split"].astype(str) == "train").sum()),
                  "test": int((datasets["lod2"].poses["split"].astype(str) == "test").sum())},
        "aoi": {"center_xy": list(center_xy), "size": list(size), "grid": grid.as_dict(), "crs": crs,
                "image_size": list(image_size), "common_buildings": common_buildings},
        "train_settings": settings, "seconds": round(time.perf_counter() - t0, 2),
    }
    write_text(out / "lod_swap.md", lod_swap_markdown(result))
    write_json(out / "lod_swap.json", result)  # last: it marks the experiment finished
    return result


def pair_sheet(datasets: dict[str, Any], common: Any, out: Path, n: int = 6, seed: int = 0) -> Path:
    """The same ``n`` common training poses in both models, edges over faces, side by side."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    tr = common[common["split"] == "train"]
    take = tr.iloc[np.sort(np.random.default_rng(seed).choice(len(tr), min(n, len(tr)), replace=False))]
    fig, axes = plt.subplots(len(take), len(datasets), figsize=(2.6 * len(datasets), 2.1 * len(take)),
                             squeeze=False, layout="constrained")
    for j, (m, ds) in enumerate(datasets.items()):
        views = take[f"view_{m}"].to_numpy()
        faces, edges = ds.read("faces", views), ds.read("edges", views)
        for i, (_, row) in enumerate(take.iterrows()):
            img = np.where(edges[i] > 0, 0.0, np.where(faces[i] > 0, 0.55, 1.0))
            ax = axes[i, j]
            ax.imshow(img, cmap="gray", vmin=0, vmax=1, interpolation="nearest")
            ax.set_xticks([])
            ax.set_yticks([])
            if i == 0:
                ax.set_title(MODEL_NAMES[m], fontsize=8)
            if j == 0:
                ax.set_ylabel(f"yaw {row['yaw_deg']:.0f}\N{DEGREE SIGN} pitch {row['pitch_deg']:.0f}\N{DEGREE SIGN}\n"
                              f"cell {int(row['ix'])},{int(row['iy'])}", fontsize=7)
    fig.suptitle("same poses, both city models (edges black, faces grey)", fontsize=8)
    return save_figure(fig, out, dpi=110)  # closes the figure


def _constant_baseline(common: Any, grid: Any, matcher: Any) -> dict[str, Any]:
    """Task A / C figures of answering the mean common training pose (circular mean of yaw) everywhere."""
    tr = common[common["split"] == "train"]
    poses = {c: tr[c].to_numpy(np.float64) for c in POSE_COLS}
    mean = interpolate(poses, np.ones((1, len(tr))), np.arange(len(tr))[None])
    out = {}
    for task, split in (("A", "train"), ("C", "test")):
        sub = common[common["split"] == split]
        if len(sub):
            pred = {c: np.repeat(v, len(sub)) for c, v in mean.items()}
            ids = sub["pose_lod2"].to_numpy() if split == "train" else None
            true = {c: sub[c].to_numpy() for c in POSE_COLS}
            out[task] = summarize(per_view(grid, true, pred, matcher if ids is not None else None, ids))
    return out


def lod_swap_markdown(result: dict[str, Any]) -> str:
    """The 2x2 table as markdown: one row per (train model, test model), task A and C columns."""
    c, mods = result["common"], result["models"]
    lines = ["Train on one city model, test on the renders of both at the same poses "
             f"(poses valid in both: {c['train']} of {result['poses']['train']} training-grid, {c['test']} of "
             f"{result['poses']['test']} mid-point).", ""]
    for info in mods.values():
        b = info.get("buildings") or {}
        lines.append(f"- {info['name']}: {b.get('kept', '?')} of {b.get('loaded', '?')} buildings kept "
                     f"({info.get('buildings_in_aoi')} in the AOI, {info.get('triangles')} triangles); valid poses "
                     f"{info['valid_train']} training, {info['valid_test']} mid-point")
    if result.get("views_png"):
        lines.append(f"- the same poses in both models: ![views]({Path(result['views_png']).name})")
    cols = [("A", "1nn"), ("A", "3nn"), ("A", "xy_err_median_m"), ("C", "D<1_2d"), ("C", "D<3_2d"),
            ("C", "D<1_4d"), ("C", "D<3_4d"), ("C", "xy_err_median_m"), ("C", "yaw_err_median_deg")]
    head = ["trained on", "tested on", *[f"{t} {k}" for t, k in cols]]
    lines += ["", "| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for tm, row in result["table"].items():
        for em, cell in row.items():
            vals = []
            for t, k in cols:
                v = cell.get(t, {}).get(k)
                vals.append("—" if v is None else f"{v:.3f}" if "err" not in k else f"{v:.1f}")
            same = " (same)" if tm == em else ""
            lines.append(f"| {mods[tm]['name']} | {mods[em]['name']}{same} | " + " | ".join(vals) + " |")
    base = result.get("baseline")
    if base:
        vals = []
        for t, k in cols:
            v = base.get(t, {}).get(k)
            vals.append("—" if v is None else f"{v:.3f}" if "err" not in k else f"{v:.1f}")
        lines.append("| constant prediction (mean pose) | either | " + " | ".join(vals) + " |")
    if result.get("cross_model"):
        from pipeline.study.cross_model import cross_model_markdown

        lines += ["", cross_model_markdown(result["cross_model"], {m: MODEL_NAMES[m] for m in MODELS})]
    return "\n".join(lines) + "\n"


# -- transfer -------------------------------------------------------------------------------------------

CURVE_METRICS = {"fit_1nn": "1nn, training views (A)", "test_D<1_2d": "D<1 2D, mid-points (C)",
                 "test_D<3_2d": "D<3 2D, mid-points (C)"}


def transfer_plot(histories: dict[str, list[dict[str, Any]]], out: Path, title: str = "") -> Path:
    """Validation loss and the task metrics per epoch of every run, on one figure."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (a1, a2) = plt.subplots(1, 2, figsize=(11, 4), dpi=110)
    colors = {"scratch": "tab:blue", "init": "tab:red"}
    labels = {"scratch": "from scratch", "init": "initialized from the source AOI"}
    styles = ("o-", "s--", "^:")
    for name, hist in histories.items():
        if not hist:
            continue
        ep = [r["epoch"] for r in hist]
        color, label = colors.get(name), labels.get(name, name)
        loss = [r.get("val_loss", r.get("train_loss")) for r in hist]
        a1.plot(ep, loss, "o-", ms=3, color=color, label=label)
        for (key, lab), st in zip(CURVE_METRICS.items(), styles, strict=True):
            vals = [r.get(key) for r in hist]
            if any(v is not None for v in vals):
                a2.plot(ep, [np.nan if v is None else v for v in vals], st, ms=3, color=color,
                        label=f"{label}: {lab}")
    a1.set_yscale("log")
    a1.set_xlabel("epoch")
    a1.set_ylabel("validation loss")
    a1.grid(alpha=0.3, which="both")
    a1.legend(fontsize=8)
    a2.set_ylim(-0.02, 1.02)
    a2.set_xlabel("epoch")
    a2.set_ylabel("share of views")
    a2.grid(alpha=0.3)
    a2.legend(fontsize=7, framealpha=0.8)
    plain_log_ticks(a1.yaxis)
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    return save_figure(fig, out)


def _short(path: Path) -> str:
    """The last two parts of a dataset path (``study/ds`` says more than ``ds``)."""
    return "/".join(path.parts[-2:])


def _final(run_dir: Path, dataset: Path) -> dict[str, Any]:
    """Task A and (when the dataset has mid-point views) task C figures of a run on its dataset."""
    out = {"A": evaluate.evaluate_run(run_dir, dataset=dataset, split="train")}
    if len(select_views(open_dataset(dataset), "test")):
        out["C"] = evaluate.evaluate_run(run_dir, dataset=dataset, split="test")
    return out


def transfer(source_dataset: str | Path | None, target_dataset: str | Path, out_dir: str | Path, *,
             train_settings: dict[str, Any] | None = None, source_run: str | Path | None = None,
             figure_format: str = "png") -> dict[str, Any]:
    """Scratch versus initialized training on ``target_dataset`` (see the module doc).

    ``source_run`` (a finished run folder) is used as it is; otherwise a run is trained on
    ``source_dataset`` into ``out_dir/source``. Writes ``transfer.png``, ``transfer.json``, ``transfer.md``.
    """
    t0 = time.perf_counter()
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    settings = _settings(train_settings)
    if source_run is None:
        if source_dataset is None:
            raise CityGeoError("transfer needs a source dataset or a source run")
        source = train_run(source_dataset, out / "source", settings)
    else:
        source = Path(source_run)
        if not (source / "config.json").is_file():
            raise CityGeoError(f"{source}: not a training run (no config.json)")
    target = Path(target_dataset)
    runs = {"scratch": train_run(target, out / "scratch", settings),
            "init": train_run(target, out / "init", settings, init=source)}
    histories = {name: read_history(r) for name, r in runs.items()}
    src_cfg = json.loads((source / "config.json").read_text())
    plot = transfer_plot(histories, out / f"transfer.{figure_format}",
                         title=f"transfer to {_short(target)}: {settings['arch']}, {settings['input']}, "
                               f"source {_short(Path(src_cfg.get('dataset', '?')))}")
    result: dict[str, Any] = {"source_run": str(source), "source_dataset": src_cfg.get("dataset"),
                              "target_dataset": str(target), "plot": str(plot), "train_settings": settings,
                              "runs": {}}
    for name, r in runs.items():
        h = histories[name]
        vals = [row.get("val_loss") for row in h if row.get("val_loss") is not None]
        result["runs"][name] = {
            "run_dir": str(r), "epochs": len(h), "final_val_loss": vals[-1] if vals else None,
            "best_val_loss": min(vals) if vals else None,
            "history": [{k: row.get(k) for k in ("epoch", "train_loss", "val_loss", *CURVE_METRICS)} for row in h],
            **_final(r, target)}
    scratch_final = result["runs"]["scratch"]["final_val_loss"]
    init_vals = [row["val_loss"] for row in result["runs"]["init"]["history"] if row.get("val_loss") is not None]
    reach = next((i + 1 for i, v in enumerate(init_vals) if scratch_final is not None and v <= scratch_final), None)
    result["init_epochs_to_scratch_final_loss"] = reach
    result["seconds"] = round(time.perf_counter() - t0, 2)
    write_text(out / "transfer.md", transfer_markdown(result))
    write_json(out / "transfer.json", result)  # last: it marks the experiment finished
    return result


def transfer_markdown(result: dict[str, Any]) -> str:
    """Scratch versus initialized: final and best validation loss and the task A / C figures."""
    lines = [f"Transfer to `{result['target_dataset']}` from the run `{result['source_run']}` "
             f"(same settings and {result['train_settings']['epochs']} epochs each); curves: "
             f"![transfer]({Path(result['plot']).name})", ""]
    cols = [("A", "1nn"), ("A", "3nn"), ("C", "D<1_2d"), ("C", "D<3_2d"), ("C", "D<3_4d"), ("C", "xy_err_median_m")]
    head = ["training", "epochs", "final val loss", "best val loss", *[f"{t} {k}" for t, k in cols]]
    lines += ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    names = {"scratch": "from scratch", "init": "initialized from source"}
    for name, r in result["runs"].items():
        vals = []
        for t, k in cols:
            v = r.get(t, {}).get(k)
            vals.append("—" if v is None else f"{v:.3f}" if "err" not in k else f"{v:.1f}")
        fl, bl = r["final_val_loss"], r["best_val_loss"]
        lines.append(f"| {names.get(name, name)} | {r['epochs']} | {'—' if fl is None else f'{fl:.4f}'} | "
                     f"{'—' if bl is None else f'{bl:.4f}'} | " + " | ".join(vals) + " |")
    reach = result.get("init_epochs_to_scratch_final_loss")
    lines += ["", "The initialized run reached the scratch run's final validation loss "
              + (f"after {reach} epoch(s)." if reach else "in none of its epochs.")]
    return "\n".join(lines) + "\n"
