"""The retrieval baseline: "store all images and search", measured against the regressor.

Database: the valid training-grid views of a dataset, each kept as a compact descriptor with its pose.
A query (a training view for task A, a mid-point view for task C) is answered with the pose of its most
similar database view (``nearest``) or with a pose interpolated from its ``k`` most similar ones
(``interpolated``: similarity-weighted mean of x and y, weighted circular mean of yaw, weighted mean of
pitch). The interpolated answer is the fair one for task C: a mid-point pose lies at a cell centre, so a
retrieved grid pose shares its 2D cell only 1 time in 4 (4D: 1 in 16).

Descriptors (one L2-normalized vector per view, stored as float16):

``thumb``    each input channel area-downsampled to 20x15 (block means of the network input: edges 0/1,
             faces 0/1, depth relative), concatenated, the database mean subtracted, L2-normalized
             (cosine similarity of centred thumbnails).
``learned``  the trained network's penultimate features (global average pool before the regression
             head) of the run ``run_dir``, centred and L2-normalized the same way.

Search: exact nearest neighbours by cosine similarity, blocked matrix products in torch (float32).

Task A is tested on the training images, so a database holding them finds every query itself (1nn 1.0
by construction): that figure is reported as it is, and beside it the ``leave_one_out`` figures, where a
query may not retrieve its own view. Measures are :mod:`learn.metrics`' (1nn / 3nn against the valid
training-grid poses, D < 1 / D < 3 in 2D and 4D, ℓ2 errors). Timing: ``query_ms_per_image`` is the
descriptor of a decoded image plus the search, per query (reading the images from the store is
``read_s`` apart, as the regressor's ``inference_ms_per_image`` excludes it); ``build_s`` the time to
read and describe the database; ``db_bytes`` the descriptors plus the poses (4 float32 per view), and
``model_bytes`` the network a ``learned`` query runs as well.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import numpy as np

from citygeo.errors import CityGeoError
from citygeo.io import write_json
from learn import data
from learn.data import LeanViews
from learn.evaluate import load_model
from learn.metrics import Grid, NearestGridPose, per_view, summarize
from learn.runs import read_config
from render.store import open_dataset
from render.verify import verify_chunks

DESCRIPTORS = ("thumb", "learned")
THUMB_WH = (20, 15)
POSE_COLS = ("x", "y", "yaw_deg", "pitch_deg")
READ_BLOCK = 1024
SEARCH_BLOCK = 2048
DB_BLOCK = 65536
MEASURES = ("1nn", "3nn", "D<1_2d", "D<3_2d", "D<1_4d", "D<3_4d", "xy_err_mean_m", "xy_err_median_m",
            "yaw_err_median_deg", "pitch_err_median_deg")


class Describer:
    """Images (B, C, h, w) float32 → raw descriptors (B, d) float32."""

    def __init__(self, descriptor: str, channels: tuple[str, ...], run_dir: str | Path | None = None) -> None:
        import torch

        if descriptor not in DESCRIPTORS:
            raise CityGeoError(f"unknown descriptor {descriptor!r}; use {' or '.join(DESCRIPTORS)}")
        self.name, self.channels, self.model = descriptor, channels, None
        self.model_bytes = 0  # the network a ``learned`` query must run besides the database
        self.factor_hw: tuple[int, int] | None = None  # the run's input (h, w) for ``learned``
        if descriptor == "learned":
            if run_dir is None:
                raise CityGeoError("descriptor 'learned' needs a trained run (run_dir)")

            cfg = read_config(Path(run_dir))
            self.model, ckpt = load_model(Path(run_dir), None, torch.device("cpu"))
            if tuple(ckpt["channels"]) != tuple(channels):
                raise CityGeoError(f"{run_dir}: the run's input is {'+'.join(ckpt['channels'])}, not "
                                   f"{'+'.join(channels)}")
            self.model.fc = torch.nn.Identity()  # penultimate features
            self.model_bytes = int(sum(p.numel() * p.element_size() for p in self.model.parameters()))
            self.factor_hw = (int(cfg["image_hw"][0]), int(cfg["image_hw"][1]))

    def __call__(self, images: np.ndarray) -> np.ndarray:
        import torch  # heavy: loaded when a descriptor is computed
        from torch.nn.functional import adaptive_avg_pool2d

        x = torch.from_numpy(images)
        with torch.inference_mode():
            if self.model is None:
                w, h = THUMB_WH
                return adaptive_avg_pool2d(x, (h, w)).flatten(1).numpy()
            return self.model(x).float().numpy()


def normalize(raw: np.ndarray, mean: np.ndarray) -> np.ndarray:
    """Centred, L2-normalized float16 descriptors (an all-mean view gets the zero vector)."""
    v = raw.astype(np.float32) - mean
    v /= np.maximum(np.linalg.norm(v, axis=1, keepdims=True), 1e-12)
    return v.astype(np.float16)


def search(queries: np.ndarray, db: np.ndarray, k: int, exclude: np.ndarray | None = None
           ) -> tuple[np.ndarray, np.ndarray]:
    """Exact top-``k`` cosine similarities and database rows, each (n, k), best first.

    ``exclude[i]`` is a database row query ``i`` may not retrieve (-1: none), for leave-one-out.
    """
    import torch

    k = min(k, len(db) - (1 if exclude is not None else 0))
    if k < 1:
        raise CityGeoError("the retrieval database is too small")
    db16 = torch.from_numpy(np.ascontiguousarray(db))
    sims = np.empty((len(queries), k), np.float32)
    rows = np.empty((len(queries), k), np.int64)
    with torch.inference_mode():
        for s in range(0, len(queries), SEARCH_BLOCK):
            q = torch.from_numpy(np.ascontiguousarray(queries[s:s + SEARCH_BLOCK])).float()
            ex = None if exclude is None else torch.from_numpy(np.asarray(exclude[s:s + SEARCH_BLOCK], np.int64))
            best_v = best_i = None
            for d0 in range(0, len(db16), DB_BLOCK):  # float32 copies of one database block at a time
                sim = q @ db16[d0:d0 + DB_BLOCK].float().T
                if ex is not None:
                    hit = (ex >= d0) & (ex < d0 + sim.shape[1])
                    sim[torch.arange(len(q))[hit], ex[hit] - d0] = -torch.inf
                v, i = torch.topk(sim, min(k, sim.shape[1]), dim=1)
                i = i + d0
                if best_v is not None:
                    v, j = torch.topk(torch.cat([best_v, v], 1), k, dim=1)
                    i = torch.gather(torch.cat([best_i, i], 1), 1, j)
                best_v, best_i = v, i
            sims[s:s + len(q)], rows[s:s + len(q)] = best_v.numpy(), best_i.numpy()
    return sims, rows


def interpolate(poses: dict[str, np.ndarray], sims: np.ndarray, rows: np.ndarray) -> dict[str, np.ndarray]:
    """Pose from the ``k`` best matches: weights ∝ max(similarity, 0) (equal weights if all are ≤ 0)."""
    w = np.maximum(sims.astype(np.float64), 0.0)
    zero = w.sum(1) <= 0
    w[zero] = 1.0
    w /= w.sum(1, keepdims=True)
    yaw = np.deg2rad(poses["yaw_deg"][rows])
    out = {k: (w * poses[k][rows]).sum(1) for k in ("x", "y", "pitch_deg")}
    out["yaw_deg"] = np.rad2deg(np.arctan2((w * np.sin(yaw)).sum(1), (w * np.cos(yaw)).sum(1))) % 360.0
    return out


def _describe(ds: Any, views: np.ndarray, channels: tuple[str, ...], factor: int, describer: Describer,
              progress: bool, desc: str) -> tuple[np.ndarray, float, float]:
    """Raw descriptors of ``views``, the seconds spent reading and the seconds spent describing."""
    lv = LeanViews(ds, views, None, channels, factor)
    out: list[np.ndarray] = []
    read_s = desc_s = 0.0
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=len(views), desc=desc, unit="view", leave=False, disable=None)
    for s in range(0, len(views), READ_BLOCK):
        t0 = time.perf_counter()
        images = lv.images(np.arange(s, min(len(views), s + READ_BLOCK)))
        t1 = time.perf_counter()
        out.append(describer(images))
        desc_s += time.perf_counter() - t1
        read_s += t1 - t0
        if bar is not None:
            bar.update(len(images))
    if bar is not None:
        bar.close()
    return (np.concatenate(out) if out else np.empty((0, 0), np.float32)), read_s, desc_s


def _metrics(grid: Any, true: dict[str, np.ndarray], pred: dict[str, np.ndarray], matcher: Any,
             true_ids: np.ndarray | None) -> dict[str, Any]:
    return summarize(per_view(grid, true, pred, matcher, true_ids))


def retrieval_run(dataset_dir: str | Path, out_dir: str | Path | None = None, *, input: str = "edges+faces",
         descriptor: str = "thumb", k: int = 4, split: str = "train", db_split: str = "train",
         run_dir: str | Path | None = None, progress: bool = True) -> dict[str, Any]:
    """The retrieval baseline ("store all images and search") on a dataset, measured like the regressor.

    Parameters
    ----------
    dataset_dir : str or Path
        The dataset folder (``citygeo render``).
    out_dir : str or Path, optional
        Where to write ``retrieval_<split>.json`` (none written without it).
    input : str
        The lean image types of the descriptor (``edges``, ``edges+faces``, ...).
    descriptor : {"thumb", "learned"}
        ``thumb``: centred 20x15 thumbnails; ``learned``: the network of ``run_dir``'s penultimate features.
    k : int
        The neighbours of the interpolated answer.
    split : {"train", "test"}
        The queries: training views (task A) or mid-point views (task C).
    db_split : {"train"}
        The database: the training grid.
    run_dir : str or Path, optional
        The trained run of a ``learned`` descriptor.
    progress : bool
        Show a progress bar (it switches itself off where stderr is not a terminal).

    Returns
    -------
    dict
        ``nearest`` and ``interpolated`` (and for task A ``leave_one_out``) metrics, timings (``build_s``,
        ``query_ms_per_image``, ``read_s``) and sizes (``db_bytes``, ``model_bytes``).

    Raises
    ------
    CityGeoError
        An unknown descriptor, split or ``k``, too few valid views, or a ``learned`` descriptor without a fitting run.
    """
    if descriptor not in DESCRIPTORS:
        raise CityGeoError(f"unknown descriptor {descriptor!r}; use {' or '.join(DESCRIPTORS)}")
    if split not in ("train", "test"):
        raise CityGeoError(f"unknown split {split!r}; use train (task A) or test (task C)")
    if db_split != "train":
        raise CityGeoError(f"database split {db_split!r}: the database is the training grid (train)")
    if k < 1:
        raise CityGeoError(f"k {k}: must be at least 1")
    ds = open_dataset(dataset_dir)
    channels = data.check_channels(ds, input)
    describer = Describer(descriptor, channels, run_dir)
    factor = 1
    if describer.factor_hw is not None:
        h, w = describer.factor_hw
        factor = data.reduction_factor(data.store_size(ds), (w, h))
    grid = Grid.from_aoi(ds.meta["aoi"])
    db_views = data.select_views(ds, "train")
    if len(db_views) < 2:
        raise CityGeoError(f"{ds.root}: only {len(db_views)} valid training views; nothing to retrieve from")
    queries = db_views if split == "train" else data.select_views(ds, "test")
    if len(queries) == 0:
        raise CityGeoError(f"{ds.root}: no valid mid-point (test) views; render the test split")
    verify_chunks(ds, channels, np.concatenate([db_views["view"].to_numpy(), queries["view"].to_numpy()]))

    # database
    t0 = time.perf_counter()
    raw_db, db_read_s, _ = _describe(ds, db_views["view"].to_numpy(), channels, factor, describer, progress,
                                     "retrieval database")
    mean = raw_db.mean(0, keepdims=True).astype(np.float32)
    db = normalize(raw_db, mean)
    db_poses = {c: db_views[c].to_numpy(np.float64) for c in POSE_COLS}
    build_s = time.perf_counter() - t0
    db_bytes = int(db.nbytes + len(db) * 4 * np.dtype(np.float32).itemsize)

    # queries: described afresh (even when they are the database images) so the timing is a real query's
    raw_q, q_read_s, q_desc_s = _describe(ds, queries["view"].to_numpy(), channels, factor, describer, progress,
                                          f"retrieval queries ({split})")
    t1 = time.perf_counter()
    q = normalize(raw_q, mean)
    sims, rows = search(q, db, k)
    search_s = time.perf_counter() - t1
    n = len(queries)

    true = {c: queries[c].to_numpy(np.float64) for c in POSE_COLS}
    ref_ids = db_views["pose"].to_numpy()
    matcher = NearestGridPose(grid, grid.units(*(db_poses[c] for c in POSE_COLS)), ref_ids)
    true_ids = queries["pose"].to_numpy() if split == "train" else None
    nearest = {c: v[rows[:, 0]] for c, v in db_poses.items()}
    result: dict[str, Any] = {
        "task": "A" if split == "train" else "C", "split": split, "db_split": db_split, "input": "+".join(channels),
        "descriptor": descriptor, "k": int(sims.shape[1]), "dims": int(db.shape[1]), "dtype": str(db.dtype),
        "n_db": len(db), "n": n,
        "nearest": _metrics(grid, true, nearest, matcher, true_ids),
        "interpolated": _metrics(grid, true, interpolate(db_poses, sims, rows), matcher, true_ids),
        "query_ms_per_image": 1e3 * (q_desc_s + search_s) / n, "descriptor_ms_per_image": 1e3 * q_desc_s / n,
        "search_ms_per_image": 1e3 * search_s / n, "read_s": db_read_s + q_read_s,
        "db_bytes": db_bytes, "model_bytes": describer.model_bytes, "build_s": build_s, "dataset": str(ds.root),
        "run_dir": None if run_dir is None else str(run_dir),
    }
    if split == "train":  # leave-one-out: the query's own view is not in its database
        t2 = time.perf_counter()
        ls, lr = search(q, db, k, exclude=np.arange(n))
        loo_s = time.perf_counter() - t2
        result["leave_one_out"] = {
            "nearest": _metrics(grid, true, {c: v[lr[:, 0]] for c, v in db_poses.items()}, matcher, true_ids),
            "interpolated": _metrics(grid, true, interpolate(db_poses, ls, lr), matcher, true_ids),
            "search_ms_per_image": 1e3 * loo_s / n}
    if out_dir is not None:
        out = Path(out_dir)
        out.mkdir(parents=True, exist_ok=True)
        write_json(out / f"retrieval_{split}.json", result)
    return result


def _fmt(v: Any) -> str:
    if v is None:
        return "—"
    if isinstance(v, float):
        return f"{v:.3f}" if abs(v) < 100 else f"{v:.0f}"
    return str(v)


def _bytes(n: float | None) -> str:
    if n is None:
        return "—"
    for unit in ("B", "KB", "MB", "GB"):
        if n < 1024 or unit == "GB":
            return f"{n:.0f} {unit}" if unit == "B" else f"{n:.1f} {unit}"
        n /= 1024
    return "—"


def _model_bytes(regressor: dict[str, Any]) -> int | None:
    """Parameter bytes (float32) of the regressor's architecture, when its metrics name it."""
    try:
        from learn.models import build_model, count_parameters  # imports torch: only for this cell

        return 4 * count_parameters(build_model(regressor["arch"], len(str(regressor["input"]).split("+"))))
    except Exception:  # noqa: BLE001 - a missing or odd key only leaves the cell empty
        return None


def retrieval_markdown(result: dict[str, Any], regressor: dict[str, Any] | None = None) -> str:
    """A side-by-side markdown table: retrieval (nearest, interpolated, and leave-one-out for task A) and
    the regressor's metrics dict (``learn.evaluate.evaluate_run``'s) when given."""
    cols: list[tuple[str, dict[str, Any]]] = [("retrieval, nearest", result["nearest"]),
                                              (f"retrieval, interpolated (k={result['k']})", result["interpolated"])]
    loo = result.get("leave_one_out")
    if loo:
        cols += [("leave-one-out, nearest", loo["nearest"]), ("leave-one-out, interpolated", loo["interpolated"])]
    if regressor is not None:
        cols.append((f"regressor ({regressor.get('arch', 'CNN')})", regressor))
    rows = [m for m in MEASURES if any(c.get(m) is not None for _, c in cols)]
    head = ["measure", *[name for name, _ in cols]]
    lines = [f"Task {result['task']} ({result['split']} views, n = {result['n']}; database {result['n_db']} "
             f"training views, descriptor `{result['descriptor']}` of {result['input']}, {result['dims']} × "
             f"{result['dtype']})", "", "| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for m in rows:
        lines.append("| " + " | ".join([m, *[_fmt(c.get(m)) for _, c in cols]]) + " |")
    n_ret = len(cols) - (regressor is not None)
    q_ms = [_fmt(result["query_ms_per_image"])] * n_ret
    mem = [_bytes(result["db_bytes"]) + (f" + {_bytes(result['model_bytes'])} model" if result.get("model_bytes")
                                         else "")] * n_ret
    if regressor is not None:
        q_ms.append(_fmt(regressor.get("inference_ms_per_image")))
        mem.append(_bytes(_model_bytes(regressor)))
    lines.append("| query ms / image | " + " | ".join(q_ms) + " |")
    lines.append("| memory (database / model) | " + " | ".join(mem) + " |")
    lines.append("")
    lines.append(f"Retrieval database built in {result['build_s']:.2f} s (reading included); query time is the "
                 f"descriptor ({result['descriptor_ms_per_image']:.3f} ms) plus the exact search "
                 f"({result['search_ms_per_image']:.3f} ms), image reading excluded as for the regressor.")
    if loo:
        lines.append("The database holds the task-A queries themselves, so plain retrieval finds each one "
                     "(1nn 1.0 by construction); leave-one-out forbids a query its own view, so its nearest "
                     "answer is always another grid pose (1nn 0 by construction) and only the interpolated one "
                     "can land on the true pose.")
    return "\n".join(lines) + "\n"
