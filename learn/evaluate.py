"""The evaluation stage: the paper's measures for one trained run (see :mod:`learn.metrics`).

``split="train"`` evaluates every valid training-grid view (tasks A and B: geo-matching, 1nn / 3nn;
for B against the shuffled labels the network was trained on); the headline figures are those of the
views the network was fitted on (role ``fit``: the paper's "images from the training set"), the 10 %
validation views, never fitted, are reported apart in ``by_role.val`` (``headline_views`` says which set
the headline is; ``all`` where the dataset is not the run's own, so no roles are known); ``split="test"``
the valid mid-point views (task C: geo-interpolation, D < 1 / D < 3). One run trained with true poses
(``--task A`` or ``C``) can be evaluated both ways: ``--split train`` gives its task-A figures, ``--split test`` its
task-C figures. The default split is the run's own task's (A, B: train; C: test).

Writes into the run folder:

``metrics.json``  the evaluation just done (whatever its split), and ``metrics_<split>.json`` the
    latest of each split. Keys: task, split, n, 1nn, 3nn, D<1_2d, D<3_2d, D<1_4d, D<3_4d, xy_err_mean_m,
    xy_err_median_m, yaw_err_mean_deg, yaw_err_median_deg, pitch_err_mean_deg, pitch_err_median_deg,
    inference_ms_per_image (the model alone, batches of ``batch_size``), images_per_s (reading included),
    ``by_role`` (the same figures for the ``fit`` and ``val`` training views, and ``all`` of them),
    ``headline_views`` (``fit``, ``all`` or ``test``: the views the top-level figures are over), ``baseline``
    (the figures of a constant prediction, the mean training label, over the same views: what a network that
    learned nothing would answer).
    1nn / 3nn are null on mid-point views.
``predictions.parquet``  GeoParquet, one row per evaluated view and split (a new evaluation of a split
    replaces that split's rows): view, pose, split, role, ix, iy, iyaw, ipitch (the view's grid cell), the
    true ``x, y, yaw_deg, pitch_deg`` (for task B the shuffled label; ``heading_deg`` and ``pred_heading_deg``
    beside the yaws, clockwise from north), ``pred_x, pred_y, pred_yaw_deg, pred_pitch_deg``, ``lat, lon`` and
    ``pred_lat, pred_lon`` (WGS84), the per-view outcomes nn1, nn3, d2, d4 (cube distances), and a point
    geometry at the answer in the AOI's CRS (geopandas reads it with its CRS).
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from citygeo.errors import CityGeoError
from citygeo.geoparquet import prediction_frame, with_heading, write_geoparquet
from citygeo.io import atomic_path, write_json
from learn import data
from learn.inference import predict
from learn.labels import LabelCodec
from learn.metrics import Grid, NearestGridPose, per_view, summarize
from learn.plots import distinctiveness_map, load_footprints
from learn.runs import VIEWS, checkpoint_path, load_checkpoint, read_config
from learn.runtime import amp_dtype, auto_threads, resolve_device, restores_torch_threads, set_threads
from render.store import open_dataset
from render.verify import verify_chunks

POSE_COLS = ("x", "y", "yaw_deg", "pitch_deg")


def dataset_path(cfg: dict[str, Any], dataset: str | Path | None, hint: str = "pass --dataset") -> Path:
    """``dataset`` if given, else the run's own dataset (``cfg``: its config.json), where it still is (``hint``:
    what the user can do when it is gone)."""
    if dataset is not None:
        return Path(dataset)
    for cand in (cfg.get("dataset"), cfg.get("dataset_abs")):
        if cand and Path(cand).is_dir():
            return Path(cand)
    raise CityGeoError(f"the run's dataset {cfg.get('dataset')} is gone; {hint}")


def default_split(task: str) -> str:
    return "test" if task == "C" else "train"


def load_model(run_dir: Path, checkpoint: str | None, device: Any) -> tuple[Any, dict[str, Any]]:
    """A run's network, loaded from one of its checkpoints, in eval mode on ``device``.

    Parameters
    ----------
    run_dir : Path
        The run folder.
    checkpoint : str or None
        ``best``, ``last``, a checkpoint path, or None for the run's selection (its task's).
    device : torch.device
        Where the network goes.

    Returns
    -------
    (torch.nn.Module, dict)
        The network and the checkpoint (``arch``, ``channels``, ``aoi``, ``orientation``, ``epoch``, ...).

    Raises
    ------
    CityGeoError
        Not a run, no such checkpoint, or a checkpoint that is not a plain citygeo one (refused unrun).
    """
    import torch

    from learn.datafiles import load_weights, require
    from learn.models import build_model  # imports torch: only when a model is loaded

    cfg = read_config(run_dir)
    ckpt = require(load_checkpoint(checkpoint_path(run_dir, checkpoint)), ("channels",), checkpoint or run_dir)
    model = build_model(ckpt["arch"], len(ckpt["channels"]))
    load_weights(model, ckpt["model"], ckpt["path"])
    model.to(device)
    if cfg.get("channels_last") and device.type == "cuda":
        model.to(memory_format=torch.channels_last)
    model.eval()
    return model, ckpt


@restores_torch_threads
def evaluate_run(run_dir: str | Path, dataset: str | Path | None = None, split: str | None = None,
         checkpoint: str | None = None, device: str = "auto", batch_size: int = 256, write: bool = True,
         progress: bool = True) -> dict[str, Any]:
    """Evaluate a trained run with the paper's measures (1nn / 3nn on training views, D < 1 / D < 3 on mid-points).

    Parameters
    ----------
    run_dir : str or Path
        The run folder (``citygeo train``, :func:`learn.train_run`).
    dataset : str or Path, optional
        The dataset to evaluate on (default: the one the run was trained on).
    split : {"train", "test"}, optional
        ``train``: the training-grid views (tasks A and B, geo-matching); ``test``: the mid-point views (task C,
        geo-interpolation). Default: the run's own task's.
    checkpoint : str, optional
        ``best``, ``last`` or a checkpoint path (default: the run's selection).
    device : str
        ``auto``, ``cpu``, ``cuda`` or ``cuda:N``.
    batch_size : int
        The inference batch size.
    write : bool
        Write ``metrics.json``, ``metrics_<split>.json`` and the split's rows of the GeoParquet
        ``predictions.parquet`` into the run folder (see the module doc).
    progress : bool
        Show a progress bar (it switches itself off where stderr is not a terminal).

    Returns
    -------
    dict
        The metrics: ``task``, ``split``, ``n``, ``1nn``, ``3nn`` (None on mid-points), ``D<1_2d``, ``D<3_2d``,
        ``D<1_4d``, ``D<3_4d``, mean and median position / yaw / pitch errors, ``inference_ms_per_image``,
        ``by_role`` (fitted and validation views), ``headline_views`` and ``baseline`` (a constant prediction's
        figures over the same views).

    Raises
    ------
    CityGeoError
        Not a run, a checkpoint that cannot be read or is refused, a dataset that is gone or does not fit the
        run, an unknown split, or no valid views to evaluate.
    """
    run_dir = Path(run_dir)
    cfg = read_config(run_dir)
    run_task = cfg["task"]
    split = split or default_split(run_task)
    if split not in ("train", "test"):
        raise CityGeoError(f"unknown split {split!r}; use train or test")
    dev = resolve_device(device)
    if dev.type == "cpu":
        set_threads(auto_threads())
    ds = open_dataset(dataset_path(cfg, dataset))
    channels = tuple(cfg["channels"])
    data.check_channels(ds, "+".join(channels))
    factor = data.reduction_factor(data.store_size(ds), (cfg["image_hw"][1], cfg["image_hw"][0]))
    model, ckpt = load_model(run_dir, checkpoint, dev)
    if tuple(ckpt["channels"]) != channels:
        raise CityGeoError(f"{ckpt['path']}: its input {'+'.join(ckpt['channels'])} is not the run's")
    codec = LabelCodec(ckpt["aoi"]["origin"], ckpt["aoi"]["size"], ckpt["orientation"])
    aoi = ds.meta["aoi"]
    grid = Grid.from_aoi(aoi)

    train = data.select_views(ds, "train")
    if len(train) == 0:
        raise CityGeoError(f"{ds.root}: no valid training views")
    run_views = pd.read_parquet(run_dir / VIEWS)
    same_views = np.array_equal(run_views["view"].to_numpy(), train["view"].to_numpy())
    if run_task == "B" and split == "train" and not same_views:
        raise CityGeoError(f"{ds.root}: not the dataset this task-B run was trained on (its shuffled labels "
                           "belong to other views)")
    by_pose = ds.poses.set_index("pose")
    if split == "train":
        views = train
        role = (run_views.set_index("view")["role"].reindex(views["view"]).fillna("other").to_numpy()
                if same_views else np.full(len(views), "other"))
        label_pose = (run_views["label_pose"].to_numpy() if same_views else views["pose"].to_numpy())
        src = by_pose.loc[label_pose]
        true = {k: src[k].to_numpy() for k in POSE_COLS}
    else:
        views = data.select_views(ds, "test")
        if len(views) == 0:
            raise CityGeoError(f"{ds.root}: no valid mid-point (test) views to evaluate; render the test split")
        role = np.full(len(views), "test")
        label_pose = None
        true = {k: views[k].to_numpy() for k in POSE_COLS}

    verify_chunks(ds, channels, views["view"].to_numpy())  # missing or corrupt chunks: an error, not zeros
    images = data.LeanViews(ds, views["view"].to_numpy(), None, channels, factor,
                         cache=data.should_cache("auto", data.LeanViews.estimate_bytes(len(views), channels,
                                                                                  tuple(cfg["image_hw"]))),
                         progress=progress)
    amp = amp_dtype(cfg.get("amp", "auto"), dev)
    t0 = time.perf_counter()
    out, model_s = predict(model, images, dev, batch_size=batch_size, amp=amp,
                           channels_last=bool(cfg.get("channels_last")) and dev.type == "cuda")
    wall = time.perf_counter() - t0
    pred = codec.decode(out)

    ref_units = grid.units(*(train[k].to_numpy() for k in POSE_COLS))
    matcher = NearestGridPose(grid, ref_units, train["pose"].to_numpy())
    outcomes = per_view(grid, true, pred, matcher if split == "train" else None, label_pose)
    task = (run_task if run_task == "B" else "A") if split == "train" else ("C" if run_task != "B" else "B")
    # the headline: the fitted views (A, B); the validation views apart (by_role); mid-points: all (C)
    head = (role == "fit") if split == "train" and (role == "fit").any() else np.ones(len(role), bool)
    headline_views = "test" if split == "test" else ("fit" if split == "train" and (role == "fit").any() else "all")
    metrics: dict[str, Any] = {"task": task, "split": split, "headline_views": headline_views,
                               **summarize({k: v if v is None else v[head] for k, v in outcomes.items()})}
    metrics.update(inference_ms_per_image=1e3 * model_s / max(1, len(views)),
                   images_per_s=len(views) / wall if wall > 0 else None, inference_batch_size=batch_size,
                   device=str(dev), amp=str(amp).replace("torch.", "") if amp else "off",
                   run_task=run_task, checkpoint=Path(ckpt["path"]).name, checkpoint_epoch=int(ckpt["epoch"]),
                   dataset=str(ds.root), arch=ckpt["arch"], input="+".join(channels),
                   orientation=ckpt["orientation"])
    if split == "train":
        metrics["by_role"] = {r: summarize({k: v[role == r] for k, v in outcomes.items()})
                              for r in ("fit", "val") if (role == r).any()}
        metrics["by_role"]["all"] = summarize(outcomes)
    metrics["baseline"] = _baseline(codec, grid, run_views, by_pose, {k: v[head] for k, v in true.items()},
                                    matcher if split == "train" else None,
                                    None if label_pose is None else label_pose[head])

    rows = pd.DataFrame({"view": views["view"].to_numpy(), "pose": views["pose"].to_numpy(), "split": split,
                         "role": role, **{k: views[k].to_numpy() for k in ("ix", "iy", "iyaw", "ipitch")},
                         **{k: true[k] for k in POSE_COLS}, **{f"pred_{k}": pred[k] for k in POSE_COLS},
                         "nn1": outcomes.get("nn1"), "nn3": outcomes.get("nn3"),
                         "d2": outcomes["d2"], "d4": outcomes["d4"]})
    if split == "test":
        rows["nn1"] = rows["nn1"].astype("boolean")
        rows["nn3"] = rows["nn3"].astype("boolean")
    rows = with_heading(with_heading(rows), "pred_yaw_deg", "pred_heading_deg")  # GIS convention beside the yaw
    rows.insert(2, "label_pose", pd.array(label_pose if label_pose is not None else [None] * len(rows),
                                          dtype="Int64"))
    if write:
        write_json(run_dir / f"metrics_{split}.json", metrics)
        write_json(run_dir / "metrics.json", metrics)
        _merge_predictions(run_dir / "predictions.parquet", rows, split, aoi.get("crs_wkt") or aoi.get("crs"))
    return metrics


def _baseline(codec: Any, grid: Any, run_views: pd.DataFrame, by_pose: pd.DataFrame, true: dict[str, np.ndarray],
              matcher: Any, true_ids: np.ndarray | None) -> dict[str, Any]:
    """The figures of answering the mean training label for every view."""
    fit = run_views[run_views["role"] == "fit"]
    src = by_pose.loc[fit["label_pose"].to_numpy()]
    mean = codec.encode(*(src[k].to_numpy() for k in POSE_COLS)).mean(0, keepdims=True)
    const = codec.decode(mean)
    n = len(true["x"])
    pred = {k: np.repeat(v, n) for k, v in const.items()}
    out = summarize(per_view(grid, true, pred, matcher, true_ids))
    out["pose"] = {k: float(v[0]) for k, v in const.items()}
    return out


def _merge_predictions(path: Path, rows: pd.DataFrame, split: str, crs: Any) -> None:
    """Replace ``split``'s rows of the predictions file; written as GeoParquet (points at the answers, in the
    AOI's CRS, with lat / lon: :func:`citygeo.geoparquet.prediction_frame`)."""
    if path.is_file():
        old = pd.read_parquet(path)
        old = old[old["split"] != split].drop(columns=[c for c in ("geometry", "lat", "lon", "pred_lat", "pred_lon")
                                                      if c in old.columns])
        rows = pd.concat([old, rows], ignore_index=True) if len(old) else rows
    with atomic_path(path) as tmp:
        write_geoparquet(prediction_frame(rows.reset_index(drop=True), crs), tmp)


def map_task(run_task: str, split: str) -> str:
    """What a map of ``split`` shows for a run trained for ``run_task``: the training views are task A (B for
    shuffled poses), the mid-point views task C, whichever task the run was trained for."""
    if split == "test":
        return "task C (mid-point views)"
    return "task B (training views, shuffled poses)" if run_task == "B" else "task A (training views)"


def make_map(run_dir: str | Path, out: str | Path, split: str | None = None, measure: str | None = None,
             aoi_dir: str | Path | None = None, dataset: str | Path | None = None, device: str = "auto") -> Path:
    """Draw a run's distinctiveness map: how well each grid cell is localized, over the AOI's footprints.

    Parameters
    ----------
    run_dir : str or Path
        The run folder; its split is evaluated first when ``predictions.parquet`` has none of it.
    out : str or Path
        The image file (png, pdf or svg by its suffix).
    split : {"train", "test"}, optional
        The views to map (default: the run's task's).
    measure : str, optional
        ``1nn``, ``3nn``, ``D<1_2d``, ``D<3_2d``, ``D<1_4d`` or ``D<3_4d`` (default: 1nn on training views, D<1_2d
        on mid-points).
    aoi_dir : str or Path, optional
        The AOI bundle for the footprints (default: the dataset's ``render.json``'s).
    dataset : str or Path, optional
        The dataset (default: the run's).
    device : str
        The device of an evaluation that must run first.

    Returns
    -------
    Path
        The file written.

    Raises
    ------
    CityGeoError
        What :func:`evaluate_run` raises, an unknown measure, or a file format other than png, pdf, svg.
    """
    run_dir = Path(run_dir)
    cfg = read_config(run_dir)
    split = split or default_split(cfg["task"])
    path = run_dir / "predictions.parquet"
    pred = pd.read_parquet(path) if path.is_file() else None
    if pred is None or not (pred["split"] == split).any():
        evaluate_run(run_dir, dataset=dataset, split=split, device=device)
        pred = pd.read_parquet(path)
    pred = pred[pred["split"] == split]
    measure = measure or ("1nn" if split == "train" else "D<1_2d")
    footprints, note = load_footprints(aoi_dir or cfg.get("aoi_dir"))
    name = run_dir.resolve().name
    name = name if "run" in name.lower() else f"run {name}"  # never "run run" (a folder named run)
    title = f"{map_task(cfg['task'], split)}: {name}, {cfg['arch']}, {'+'.join(cfg['channels'])}"
    return distinctiveness_map(pred, cfg["aoi"], Path(out), measure, split, footprints, note, title)
