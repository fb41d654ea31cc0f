"""The one run driver of ``citygeo locate MAP QUERIES -o OUT``, for every map (an AOI run, an index).

:func:`locate_dataset` reads a query dataset (``citygeo render [--poses]``, ``citygeo corrupt``; its camera
by :func:`render.store.dataset_camera`), turns each valid view into a :class:`locate.engine.Query` (its lean
images, or its label map's masks, as a photo's are), takes the priors (a flag's for all, else the table's
``gps_*`` columns, unless ``no_prior``: :mod:`locate.priors`), and locates them through
:meth:`locate.api.Map.locate_many`: the map's candidates, then :func:`locate.engine.locate_query`.
:func:`locate_photos` does the same for a folder or table of the user's own images.

**Outputs** (the output rule of :mod:`citygeo.io`: OUT is claimed with its marker first):

* ``OUT/parts/part-NNNNN.parquet`` while it runs: the answers of each chunk of ``part_size`` queries, written
  as they are done; ``OUT/progress.json`` says ``in_progress`` and the key of the map, queries and flags. A
  kill loses only the chunk in flight; a rerun with the same key resumes after the parts, one with another
  key (or after a complete run) starts over (citygeo's own files in OUT only; a folder holding anything else
  is refused);
* ``OUT/predictions.parquet`` whole at the end, the parts and ``progress.json`` then removed (GeoParquet,
  :data:`PRED_COLUMNS`: the truth where known, the network's answer ``network_*`` (an AOI run's), the
  answer ``pred_*`` (with ``pred_z``, ``pred_roll_deg``, ``pred_fov_deg``), each position with its WGS84
  ``lat, lon`` and each yaw with its ``heading_deg``; ``score``, ``confidence``, ``localized``, ``reason``,
  ``tile``, the errors,
  ``truth_rank`` (the truth's rank among the candidates), ``miss`` (the stage that lost a query more than
  5 m off: ``not_in_candidates``, ``cut_before_refinement``, ``refined_wrong``), ``ms``, the prior used, the
  confidence features and the query's ``gps_*`` columns; a point geometry at the answer). A query with no
  answer has the same columns, NaN;
* ``OUT/metrics.json``: :func:`locate.measures.locate_metrics`, ``localized_share``, ``precision_5m``,
  ``wrong_confident_share``, ``recall_at`` (the candidates' recall@1/5/25/100 within 5 m), ``misses`` (counts
  per stage), ``network`` (the AOI network alone), the paper's measures for a grid split, the settings and
  timings.

Size: the one run driver of every map and both sources of queries (datasets and PHOTOS sets), with their
parts, resumption, the one row and the one set of metrics; split, the loop, the row and the metrics would
pass the same table back and forth (and the old entry points, :func:`localize_dataset` and
:func:`localize_index_dataset`, are thin calls of it).
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
from tqdm import tqdm

from citygeo.angles import angle_diff_deg
from citygeo.errors import CityGeoError
from citygeo.geoparquet import prediction_frame, write_geoparquet
from citygeo.io import OutputKind, check_output_dir, claim_dir, output_dir, read_json, write_json
from learn.data import LeanViews, check_channels, reduction_factor, store_size
from learn.runtime import auto_threads, restores_torch_threads, set_threads
from locate.confidence import FEATURES
from locate.engine import Query
from locate.localizer import Localizer, check_same_aoi
from locate.measures import locate_metrics, paper_metrics
from locate.priors import Prior, column_priors
from locate.queryset import select_queries
from locate.search import POSE_COLUMNS, SearchConfig
from render.label_sets import ROLES, LabelSet, roles_of
from render.query_images import masks_from_roles, plan_fit
from render.store import DEPTH_MAX, LeanDataset, dataset_camera, open_dataset
from render.verify import verify_chunks

PRED_COLUMNS = ("view", "x", "y", "lat", "lon", "yaw_deg", "heading_deg", "pitch_deg", "z", "roll_deg", "fov_deg",
                "network_x", "network_y", "network_lat", "network_lon", "network_yaw_deg", "network_heading_deg",
                "network_pitch_deg", "pred_x", "pred_y", "pred_lat", "pred_lon", "pred_yaw_deg", "pred_heading_deg",
                "pred_pitch_deg", "pred_z", "pred_roll_deg", "pred_fov_deg", "score", "confidence", "localized",
                "reason", "tile", "xy_err_m", "yaw_err_deg", "truth_rank", "miss", "ms", "hypotheses", "prior_used",
                "prior_source", "form", *(f for f in FEATURES if f != "score"), "geometry")
"""The columns of ``predictions.parquet`` in file order, for every map. A table holds them in this order but
for the truth's (``x`` to ``fov_deg``, ``xy_err_m``, ``yaw_err_deg``, ``truth_rank``, ``miss``: where the
queries' poses are known; ``z``, ``roll_deg``, ``fov_deg`` where the query table has them), and the query
table's own ``gps_*`` columns (and a PHOTOS set's ``image``, ``photo``) come before ``geometry``."""
MISS_STAGES = ("not_in_candidates", "cut_before_refinement", "refined_wrong")
PARTS = "parts"
PROGRESS = "progress.json"
SEARCHED_COLUMNS = {"z": "pred_z", "roll_deg": "pred_roll_deg", "fov_deg": "pred_fov_deg"}
"""Answer columns added where the search estimated them (``--height``, ``--roll``, ``--fov-range``), each after
the truth's column where the query table has one (``z``, ``roll_deg``, ``fov_deg``)."""
METRICS = "metrics.json"
"""The metrics file of a locate output folder (beside ``predictions.parquet``)."""
LOCATE_FIGURES = tuple(f"locate.{fmt}" for fmt in ("png", "pdf", "svg"))
"""``citygeo locate --plot``'s figure in the output folder (its default place)."""


def check_frame(m: Any, ds: LeanDataset) -> None:
    """The query dataset was rendered over this map (the AOI of the run, or the index)."""
    frame = ds.meta.get("aoi", {})
    if m.kind == "aoi":
        check_same_aoi(frame, m.backend.aoi, f"the query dataset {ds.root}", f"the run {m.path}")
        return
    from citygeo.index_meta import index_crs, same_index

    if not same_index(frame, m.meta):
        from pyproj import CRS

        theirs = frame.get("crs_wkt") or frame.get("crs")
        if theirs and not CRS.from_user_input(theirs).equals(index_crs(m.meta)):
            raise CityGeoError(f"{ds.root}: its views are in {CRS.from_user_input(theirs).name}, the index {m.path} "
                               f"is in {index_crs(m.meta).name}; render the queries over this index")
        raise CityGeoError(f"{ds.root}: was not rendered over the index {m.path}; render the queries with "
                           f"`citygeo render {m.path} --poses ...`")


def query_form(ds: LeanDataset) -> str:
    """The form of a dataset's queries: ``labels``, ``corrupted`` or ``lean``."""
    if ds.has("labels"):
        return "labels"
    return "corrupted" if ds.meta.get("corruption") else "lean"


def dataset_priors(m: Any, q: pd.DataFrame, prior: Prior | None, radius: float | None, no_prior: bool
                   ) -> tuple[list[Prior | None], list[str | None]]:
    """Per query: the prior (a flag's for all, else the table's ``gps_*`` columns unless ``no_prior``) and its
    source (``flag``, ``gps columns``)."""
    if prior is not None:
        return [prior] * len(q), ["flag"] * len(q)
    if no_prior:
        return [None] * len(q), [None] * len(q)
    ps = column_priors(m.meta, q, radius)
    return ps, ["gps columns" if p is not None else None for p in ps]


class DatasetQueries:
    """The queries of a dataset, chunk by chunk (their images read per chunk)."""

    def __init__(self, m: Any, ds: LeanDataset, q: pd.DataFrame, flags: dict[str, Any]) -> None:
        self.m, self.ds, self.q, self.flags = m, ds, q, flags
        self.camera = dataset_camera(ds)
        self.form = query_form(ds)
        self.score = flags.get("score")
        if m.kind == "aoi":
            loc = m.backend
            check_channels(ds, "+".join(loc.channels))
            self.factor = reduction_factor(store_size(ds), (loc.image_hw[1], loc.image_hw[0]))
        if self.form != "labels":
            check_channels(ds, "edges+faces")
            names = {"edges", "faces"} | (set(m.backend.channels) if m.kind == "aoi" else set())
            verify_chunks(ds, sorted(names), q["view"].to_numpy())  # a damaged store refused before OUT is made

    def build(self, rows: pd.DataFrame) -> list[Query | str]:
        ds, views = self.ds, rows["view"].to_numpy()
        unknown = sky = None
        if self.form == "labels":
            edges, faces, sky, unknown = label_queries(ds, views)
        else:
            verify_chunks(ds, ["edges", "faces"], views)
            edges, faces = ds.read("edges", views), ds.read("faces", views)
            if ds.has("unknown"):
                unknown = ds.read("unknown", views)
            if self.score == "silhouette":
                sky = depth_sky(ds, views, faces)
        net = None
        if self.m.kind == "aoi" and self.form != "labels":
            loc = self.m.backend
            verify_chunks(ds, list(loc.channels), views)
            net = LeanViews(ds, views, None, loc.channels, self.factor).images(np.arange(len(views)))
        f = self.flags
        out: list[Query | str] = []
        for i in range(len(views)):
            qq = Query(edges[i], faces[i], self.camera, form=self.form,
                       unknown=None if unknown is None else unknown[i], sky=None if sky is None else sky[i],
                       fov_range=f.get("fov_range"), roll=bool(f.get("roll")), height=bool(f.get("height")),
                       score=self.score, name=str(views[i]))
            if net is not None:
                qq.extra["network_input"] = net[i:i + 1]
            out.append(qq)
        return out


def run_key(m: Any, queries: Any, flags: dict[str, Any]) -> str:
    """The key of a run: the map, the queries and the flags (a rerun with the same key resumes)."""
    from citygeo.io import json_digest

    ident = m.meta.get("id") if m.kind == "index" else (read_json(Path(m.path) / "config.json", missing_ok=True) or {})
    return json_digest({"map": str(Path(m.path).resolve()), "map_id": ident, "queries": str(Path(queries).resolve()),
                        "flags": {k: v for k, v in sorted(flags.items()) if k not in ("progress",)}}, 16)


def _start(out: Path, key: str, inputs: list[Any]) -> pd.DataFrame | None:
    """Claim ``out`` (the output rule) and return the rows of a run of the same key to resume (None: none);
    a run of another key is cleared (citygeo's own entries only) and this one marked in progress."""
    import shutil

    check_output_dir(out, LOCATE_KIND, inputs, replace=True)  # nothing in it that citygeo did not write
    target = claim_dir(out, LOCATE_KIND, inputs)
    prog = read_json(target / PROGRESS, missing_ok=True) or {}
    parts = target / PARTS
    if prog.get("key") == key and prog.get("state") == "in_progress" and parts.is_dir():
        files = sorted(parts.glob("part-*.parquet"))
        return pd.concat([pd.read_parquet(f) for f in files], ignore_index=True) if files else None
    for name in LOCATE_KIND.holds:
        for p in target.glob(name):
            if p.name == ".citygeo.json":
                continue
            shutil.rmtree(p) if p.is_dir() else p.unlink()
    parts.mkdir(exist_ok=True)
    write_json(target / PROGRESS, {"state": "in_progress", "key": key, "started": time.time()})
    return None


def _write_part(out: Path, rows: pd.DataFrame, index: int) -> None:
    from citygeo.io import atomic_path

    with atomic_path(out / PARTS / f"part-{index:05d}.parquet") as tmp:
        rows.to_parquet(tmp, index=False)


def locate_dataset(m: Any, queries_dir: str | Path, out_dir: str | Path | None = None, *,
                   split: str | None = None, limit: int | None = None, prior: Prior | None = None,
                   radius: float | None = None, no_prior: bool = False, fov_range: tuple[float, float] | None = None,
                   roll: bool = False, height: bool = False, score: str | None = None, progress: bool = True,
                   part_size: int = 16, on_part: Callable[[int], None] | None = None) -> dict[str, Any]:
    """Locate every valid view of a query dataset over a map (an AOI run or an index), resumably.

    Parameters
    ----------
    m : locate.api.Map
        The map (:func:`locate.api.open_map`).
    queries_dir : str or Path
        The query dataset (rendered over the map).
    out_dir : str or Path, optional
        The output folder (nothing is written without it).
    split : str, optional
        A grid dataset's split (a run's: ``train`` or ``test``, default ``test``).
    limit : int, optional
        At most this many queries, spread over the set.
    prior : locate.priors.Prior, optional
        A prior for every query.
    radius : float, optional
        The radius of the table's priors (default their ``gps_radius_m``).
    no_prior : bool
        Ignore the table's ``gps_*`` columns.
    fov_range : (float, float), optional
        Search the horizontal field of view in this range.
    roll : bool
        Search the roll.
    height : bool
        Search the camera height.
    score : str, optional
        ``lean`` or ``silhouette`` (default by the query: silhouette for label maps).
    progress : bool
        A progress bar (it switches itself off where stderr is not a terminal).
    part_size : int
        Queries per part file (the most a kill loses).
    on_part : callable, optional
        Called with each part's number once it is written (a test's kill hook).

    Returns
    -------
    dict
        ``metrics``, ``predictions`` (the GeoDataFrame written) and ``located`` (the answers of this call's
        queries, :class:`locate.api.Located`; resumed ones are not repeated).

    Raises
    ------
    CityGeoError
        A dataset not rendered over the map, no valid queries, a bad split or limit, a prior that misses the map,
        or an output folder that is not a locate output.
    """
    inputs = [m.path, queries_dir, *([m.backend.cfg.get("aoi_dir")] if m.kind == "aoi" else [])]
    inputs = [i for i in inputs if i]
    if out_dir is not None:
        check_output_dir(Path(out_dir), LOCATE_KIND, inputs, replace=True)
    ds = open_dataset(queries_dir)
    check_frame(m, ds)
    if m.kind == "index" and split is not None:
        raise CityGeoError(f"--split {split}: applies to a grid dataset of a training run, not to the index {m.path}")
    queries, grid_split = select_queries(ds, split, limit)
    flags = {"split": split, "limit": limit, "prior": None if prior is None else prior.as_dict(), "radius": radius,
             "no_prior": no_prior, "fov_range": list(fov_range) if fov_range else None, "roll": roll,
             "height": height, "score": score, "search": m.backend.locate_config.as_dict(),
             "refine": getattr(m.backend, "refine", "local"),
             "seeds": getattr(getattr(m.backend, "config", None), "seeds", None) if m.kind == "aoi" else None}
    source = DatasetQueries(m, ds, queries, {"fov_range": fov_range, "roll": roll, "height": height, "score": score})
    priors, sources = dataset_priors(m, queries, prior, radius, no_prior)
    if m.kind == "aoi" and m.backend.device.type == "cpu":
        set_threads(auto_threads())
    res = _run(m, queries, source.build, priors, sources, out_dir, run_key(m, queries_dir, flags), inputs,
               progress=progress, part_size=part_size, on_part=on_part)
    pred = res["predictions"]
    metrics = run_metrics(pred, queries, m, source.camera, fov_range, roll, height)
    if grid_split is not None and "x" in pred.columns:
        p = {k: pred[f"pred_{k}"].to_numpy() for k in ("x", "y", "yaw_deg", "pitch_deg")}
        metrics.update(paper_metrics(ds.meta["aoi"], ds.poses, queries, grid_split, p))
        if "network" in metrics:
            nw = {k: pred[f"network_{k}"].to_numpy() for k in ("x", "y", "yaw_deg", "pitch_deg")}
            metrics["network"].update(paper_metrics(ds.meta["aoi"], ds.poses, queries, grid_split, nw))
    metrics.update({"split": grid_split, "queries": str(ds.root), "query_kind": source.form,
                    "score_mode": score or ("silhouette" if source.form == "labels" else "lean"),
                    "corruption": ds.meta.get("corruption"), "read_s": res["read_s"], "wall_s": res["wall_s"],
                    "cpu_ms_per_query": cpu_ms(res),
                    "resumed": res["resumed"], "load_average": round(os.getloadavg()[0], 2),
                    "n_with_prior": int(sum(p is not None for p in priors))})
    if out_dir is not None:
        _finish(Path(out_dir), pred, metrics)
    return {"metrics": metrics, "predictions": pred, "located": res["located"], "source": source,
            "priors": dict(zip(queries["view"].astype(str), priors, strict=True))}


IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg")
PHOTO_TABLES = (".csv", ".parquet")


def is_photo_set(path: str | Path) -> bool:
    """Whether QUERIES is a set of the user's images (a folder of photos or label maps, or a CSV/Parquet table
    of image paths) rather than a query dataset (told apart by its marker, ``render.json``)."""
    p = Path(path)
    if p.is_file():
        if p.suffix.lower() in PHOTO_TABLES:
            return True
        raise CityGeoError(f"{p}: a file; give a query dataset folder, a folder of images, or a CSV/Parquet table "
                           "of image paths")
    if not p.exists():
        raise CityGeoError(f"{p}: no such query dataset, folder or table")
    return not (p / "render.json").is_file()


def photo_table(path: str | Path) -> pd.DataFrame:
    """The images of a PHOTOS set, one row each: ``view`` (its name), ``image`` (a label map or masks' path),
    ``photo`` (the photo beside it, for EXIF) and the table's own columns (``gps_lat``, ``gps_lon``,
    ``gps_radius_m``, ``fov_deg``, ``label_set``, a truth's ``x, y, yaw_deg, pitch_deg``)."""
    p = Path(path)
    if p.is_dir():
        files = sorted(f for f in p.iterdir() if f.is_file() and f.suffix.lower() in IMAGE_SUFFIXES
                       and not f.name.startswith("."))
        pngs = {f.stem: f for f in files if f.suffix.lower() == ".png"}
        rows = []
        for f in files:
            if f.suffix.lower() == ".png":
                photo = next((g for g in files if g.stem == f.stem and g.suffix.lower() != ".png"), None)
                rows.append({"view": f.name, "image": str(f), "photo": str(photo) if photo else None})
            elif f.stem not in pngs:
                rows.append({"view": f.name, "image": None, "photo": str(f)})
        if not rows:
            raise CityGeoError(f"{p}: no PNG or JPEG images")
        return pd.DataFrame(rows)
    t = pd.read_csv(p) if p.suffix.lower() == ".csv" else pd.read_parquet(p)
    col = "image" if "image" in t.columns else "path" if "path" in t.columns else None
    if col is None:
        raise CityGeoError(f"{p}: the table needs an image column (image or path) of label maps' or photos' paths")
    t = t.rename(columns={col: "image"}).reset_index(drop=True)

    def resolve(v: Any) -> str | None:
        if v is None or (isinstance(v, float) and not np.isfinite(v)) or str(v) == "":
            return None
        q = Path(str(v))
        return str(q if q.is_absolute() else p.parent / q)

    t["image"] = [resolve(v) for v in t["image"]]
    t["photo"] = [resolve(v) for v in t["photo"]] if "photo" in t.columns else None
    if "view" not in t.columns:
        t.insert(0, "view", [Path(v).name if v else f"row {i}" for i, v in enumerate(t["image"])])
    return t


class PhotoQueries:
    """The queries of a PHOTOS set (:func:`photo_table`): each image read into a query, or why it cannot be."""

    def __init__(self, m: Any, flags: dict[str, Any]) -> None:
        self.m, self.flags = m, flags

    def build(self, rows: pd.DataFrame) -> list[Query | str]:
        f = self.flags
        out: list[Query | str] = []
        for _, r in rows.iterrows():
            img = r.get("image")
            photo = r.get("photo") if isinstance(r.get("photo"), str) else None
            if not isinstance(img, str):
                out.append("a photo needs its segmentation: a label map (PNG) of the same name beside it")
                continue
            ls = r.get("label_set") if isinstance(r.get("label_set"), str) else f.get("label_set")
            fov = r.get("fov_deg") if "fov_deg" in r.index and pd.notna(r.get("fov_deg")) else f.get("fov")
            try:
                if ls is None:
                    raise CityGeoError(f"{img}: which classes are its ids? give --label-set (or a label_set column)")
                q = self.m.query_from_files(labels=img, label_set=ls, photo=photo,
                                            fov=None if fov is None else float(fov), fov_range=f.get("fov_range"),
                                            roll=f.get("roll", False), height=f.get("height", False),
                                            fit=f.get("fit", "auto"), lines=f.get("lines", False) and photo is not None,
                                            score=f.get("score"), use_exif_prior=not f.get("no_prior"))
                q.name = str(r["view"])
                out.append(q)
            except CityGeoError as exc:
                out.append(str(exc))
        return out


def locate_photos(m: Any, photos: str | Path, out_dir: str | Path | None = None, *, label_set: str | None = None,
                  fov: float | None = None, fit: str = "auto", lines: bool = False, limit: int | None = None,
                  prior: Prior | None = None, radius: float | None = None, no_prior: bool = False,
                  fov_range: tuple[float, float] | None = None, roll: bool = False, height: bool = False,
                  score: str | None = None, progress: bool = True, part_size: int = 16,
                  on_part: Callable[[int], None] | None = None) -> dict[str, Any]:
    """Locate the user's own images over a map: one row per image, an unreadable one with its ``reason``.

    Parameters
    ----------
    m : locate.api.Map
        The map (:func:`locate.api.open_map`).
    photos : str or Path
        A folder of label maps (PNG; each with its photo of the same name for EXIF) or a CSV/Parquet table of
        image paths (:func:`photo_table`).
    out_dir : str or Path, optional
        The output folder (as :func:`locate_dataset`'s: parts, resumption, predictions, metrics).
    label_set : str, optional
        The label maps' classes (a table's ``label_set`` column wins).
    fov : float, optional
        The images' horizontal field of view (a table's ``fov_deg`` column, or a photo's EXIF, wins).
    fit : {"auto", "crop", "pad"}
        To the map camera's aspect.
    lines : bool
        Add line segments detected in each photo to its edges.
    limit : int, optional
        Only the first ``limit`` images.
    prior : locate.priors.Prior, optional
        A prior for every image.
    radius : float, optional
        The radius of the table's priors.
    no_prior : bool
        Ignore the table's ``gps_*`` columns and the photos' EXIF GPS.
    fov_range : (float, float), optional
        Search the field of view in this range.
    roll : bool
        Search the roll.
    height : bool
        Search the camera height.
    score : str, optional
        ``lean`` or ``silhouette``.
    progress : bool
        A progress bar.
    part_size : int
        Images per part file.
    on_part : callable, optional
        Called with each part's number once it is written.

    Returns
    -------
    dict
        ``metrics``, ``predictions`` and ``located``, as :func:`locate_dataset`'s.

    Raises
    ------
    CityGeoError
        No images, a table without an image column, a prior that misses the map, or an output folder that is
        not a locate output.
    """
    table = photo_table(photos)
    if limit is not None:
        if limit < 1:
            raise CityGeoError(f"--limit {limit}: must be at least 1")
        table = table.iloc[:limit].reset_index(drop=True)
    flags = {"label_set": label_set, "fov": fov, "fit": fit, "lines": lines, "limit": limit,
             "prior": None if prior is None else prior.as_dict(), "radius": radius, "no_prior": no_prior,
             "fov_range": list(fov_range) if fov_range else None, "roll": roll, "height": height, "score": score,
             "search": m.backend.locate_config.as_dict()}
    source = PhotoQueries(m, {**flags, "fov_range": fov_range})
    priors, sources = dataset_priors(m, table, prior, radius, no_prior)
    inputs = [m.path, photos]
    if out_dir is not None:
        check_output_dir(Path(out_dir), LOCATE_KIND, inputs, replace=True)
    res = _run(m, table, source.build, priors, sources, out_dir, run_key(m, photos, flags), inputs,
               progress=progress, part_size=part_size, on_part=on_part)
    pred = res["predictions"]
    metrics = run_metrics(pred, table, m, m.camera, fov_range, roll, height)
    metrics.update({"queries": str(photos), "query_kind": "photos", "wall_s": res["wall_s"],
                    "cpu_ms_per_query": cpu_ms(res), "resumed": res["resumed"],
                    "unreadable": int((~np.isfinite(pred["pred_x"].to_numpy(np.float64))
                                       & pred["form"].isna().to_numpy()).sum()),
                    "load_average": round(os.getloadavg()[0], 2)})
    if out_dir is not None:
        _finish(Path(out_dir), pred, metrics)
    return {"metrics": metrics, "predictions": pred, "located": res["located"], "source": source,
            "priors": dict(zip(table["view"].astype(str), priors, strict=True))}


def relocate(m: Any, queries: Any, row: pd.Series, res: dict[str, Any]) -> Any:
    """One query of a finished run located again (the figure of a query resumed from parts)."""
    src = res["source"]
    rows = src.q[src.q["view"].astype(str) == str(row["view"])] if hasattr(src, "q") else \
        photo_table(queries).pipe(lambda t: t[t["view"].astype(str) == str(row["view"])])
    q = src.build(rows)[0]
    if isinstance(q, str):
        raise CityGeoError(q)
    return m.locate(q, res["priors"].get(str(row["view"])))


def _run(m: Any, items: pd.DataFrame, build: Callable[[pd.DataFrame], list[Query | str]],
         priors: list[Prior | None], sources: list[str | None], out_dir: str | Path | None, key: str,
         inputs: list[Any], *, progress: bool, part_size: int, on_part: Callable[[int], None] | None
         ) -> dict[str, Any]:
    """The loop of every run: chunks of queries located and written as parts (see the module doc)."""
    out = Path(out_dir) if out_dir is not None else None
    done = _start(out, key, inputs) if out is not None else None
    done_ids = set(done["view"].astype(str)) if done is not None else set()
    todo = [i for i, v in enumerate(items["view"].astype(str)) if v not in done_ids]
    part0 = len(list((out / PARTS).glob("part-*.parquet"))) if out is not None else 0
    bar = tqdm(total=len(todo), desc="locate", unit="query", leave=False, disable=None) if progress else None
    frames = [done] if done is not None else []
    located: list[Any] = []
    t0, c0 = time.perf_counter(), time.process_time()
    read_s = 0.0
    try:
        for n, s in enumerate(range(0, len(todo), part_size)):
            idx = todo[s:s + part_size]
            rows = items.iloc[idx]
            tr = time.perf_counter()
            qs = build(rows)
            read_s += time.perf_counter() - tr
            good = [j for j, q in enumerate(qs) if not isinstance(q, str)]
            answers = m.locate_many([qs[j] for j in good], [priors[idx[j]] for j in good],
                                    [sources[idx[j]] for j in good]) if good else []
            by = dict(zip(good, answers, strict=True))
            recs = [row_of(m, rows.iloc[j], by.get(j), qs[j] if isinstance(qs[j], str) else None)
                    for j in range(len(idx))]
            located += answers
            frame = pd.DataFrame(recs)
            if out is not None:
                _write_part(out, frame, part0 + n)
                if on_part is not None:
                    on_part(part0 + n)
            frames.append(frame)
            if bar is not None:
                bar.update(len(idx))
    finally:
        if bar is not None:
            bar.close()
    table = pd.concat(frames, ignore_index=True) if frames else pd.DataFrame()
    order = {v: i for i, v in enumerate(items["view"].astype(str))}
    table = table.iloc[np.argsort([order[str(v)] for v in table["view"]], kind="stable")].reset_index(drop=True)
    table = _ordered(table)
    pred = prediction_frame(table, m.meta.get("crs_wkt") or m.meta.get("crs"))
    return {"predictions": pred, "located": located, "read_s": round(read_s, 3),
            "wall_s": round(time.perf_counter() - t0, 3), "cpu_s": round(time.process_time() - c0, 3),
            "located_here": len(located), "resumed": len(done_ids)}


def row_of(m: Any, truth: pd.Series, a: Any, error: str | None) -> dict[str, Any]:
    """One prediction row (see the module doc): the same columns with or without an answer."""
    from locate.candidates import truth_rank
    from locate.engine import miss_stage

    rec: dict[str, Any] = {"view": truth["view"]}
    has_truth = all(c in truth.index and pd.notna(truth[c]) for c in ("x", "y", "yaw_deg", "pitch_deg"))
    for c in ("x", "y", "yaw_deg", "pitch_deg", "z", "roll_deg", "fov_deg"):
        if c in truth.index:
            rec[c] = float(truth[c]) if pd.notna(truth[c]) else np.nan
    r = a.result if a is not None else None
    pose = r.pose if r is not None else np.full(len(POSE_COLUMNS), np.nan)
    net = r.network if r is not None and r.network is not None else np.full(4, np.nan)
    rec.update({f"network_{c}": float(net[i]) for i, c in enumerate(("x", "y", "yaw_deg", "pitch_deg"))})
    rec.update(pred_x=pose[0], pred_y=pose[1], pred_yaw_deg=pose[2] % 360.0 if np.isfinite(pose[2]) else np.nan,
               pred_pitch_deg=pose[3], pred_z=pose[4], pred_roll_deg=pose[5], pred_fov_deg=pose[6])
    if a is not None and a.query is not None and a.query.file is not None and np.isfinite(pose[6]):
        rec["pred_fov_deg"] = float(a.query.file.fit.source_fov(pose[6]))
    rec.update(score=r.score if r is not None else np.nan,
               confidence=r.confidence if r is not None else np.nan,
               localized=bool(r.localized) if r is not None else False,
               reason=(r.reason if r is not None else error),
               tile=(a.tile or "") if a is not None else "")
    if has_truth:
        x, y = float(truth["x"]), float(truth["y"])
        rec["xy_err_m"] = float(np.hypot(pose[0] - x, pose[1] - y))
        rec["yaw_err_deg"] = float(angle_diff_deg(pose[2], float(truth["yaw_deg"])))
        rank = truth_rank(r.candidates.poses, x, y) if r is not None else None
        rec["truth_rank"] = float(rank) if rank is not None else np.nan
        rec["miss"] = miss_stage(r, x, y) if r is not None else "not_in_candidates"
    rec.update(ms=1e3 * r.seconds if r is not None else 0.0, hypotheses=int(r.hypotheses) if r is not None else 0,
               prior_used=bool(r is not None and r.prior is not None),
               prior_source=(r.prior_source if r is not None and r.prior is not None else None),
               form=r.form if r is not None else None)
    feats = r.features if r is not None else {}
    for k in FEATURES:
        if k != "score":
            rec[k] = float(feats.get(k, np.nan))
    for c in truth.index:
        if c.startswith("gps_") or c in ("image", "photo"):
            rec[c] = truth[c]
    return rec


def _ordered(table: pd.DataFrame) -> pd.DataFrame:
    """The columns in :data:`PRED_COLUMNS` order, the table's own ones last."""
    if len(table.columns) == 0:
        return table
    for c in ("reason", "prior_source", "form", "miss", "tile"):
        if c in table.columns:
            table[c] = table[c].astype(object)
    cols = [c for c in PRED_COLUMNS if c in table.columns]
    return table[cols + [c for c in table.columns if c not in cols]]


def cpu_ms(res: dict[str, Any]) -> float | None:
    """The process CPU milliseconds per query located in this call (all threads; resumed queries not counted)."""
    n = res["located_here"]
    return round(1e3 * res["cpu_s"] / n, 1) if n else None


def run_metrics(pred: pd.DataFrame, queries: pd.DataFrame, m: Any, camera: Any,
                fov_range: tuple[float, float] | None, roll: bool, height: bool) -> dict[str, Any]:
    """The measures of ``metrics.json`` (see the module doc)."""
    from locate.candidates import RECALL_AT

    n = len(pred)
    loc = pred["localized"].to_numpy(bool) if n else np.zeros(0, bool)
    ms = pred["ms"].to_numpy(np.float64) if n else np.zeros(0)
    out: dict[str, Any] = {"n": int(n), "map": m.kind, "ms_per_query": float(ms.mean()) if n else None,
                           "hypotheses_per_query": float(pred["hypotheses"].mean()) if n else None,
                           "localized_share": float(loc.mean()) if n else None,
                           "answered_share": float(np.isfinite(pred["pred_x"]).mean()) if n else None}
    if "xy_err_m" in pred.columns and n:
        true = {c: pred[c].to_numpy(np.float64) for c in ("x", "y", "yaw_deg", "pitch_deg")}
        p = {"x": pred["pred_x"].to_numpy(), "y": pred["pred_y"].to_numpy(), "yaw_deg": pred["pred_yaw_deg"].to_numpy(),
             "pitch_deg": pred["pred_pitch_deg"].to_numpy()}
        good = np.isfinite(p["x"])
        for k in p:
            p[k] = np.where(good, p[k], 1e9 if k in ("x", "y") else 0.0)
        out.update(locate_metrics(true, p, ms))
        near = pred["xy_err_m"].fillna(np.inf).to_numpy() < 5.0
        out["precision_5m"] = float(near[loc].mean()) if loc.any() else None
        out["wrong_confident_share"] = float((loc & ~near).mean())
        out["wrong_high_confidence_share"] = float(((pred["confidence"].fillna(0) >= 0.9) & ~near).mean())
        ranks = pred["truth_rank"].to_numpy(np.float64)
        out["recall_at"] = {f"recall@{k}": float(np.mean(np.nan_to_num(ranks, nan=np.inf) <= k)) for k in RECALL_AT}
        misses = pred["miss"].dropna().astype(str)
        out["misses"] = {s: int((misses == s).sum()) for s in MISS_STAGES}
        if m.kind == "aoi":
            nw = {k: pred[f"network_{k}"].to_numpy(np.float64) for k in ("x", "y", "yaw_deg", "pitch_deg")}
            out["network"] = locate_metrics(true, nw, np.zeros(n))
        searched = tuple(c for c, on in (("z", height), ("roll_deg", roll), ("fov_deg", fov_range is not None)) if on)
        truth_extra = extra_truth(queries, camera, searched)
        out.update(camera_errors(truth_extra, {c: pred[f"pred_{c}"].to_numpy(np.float64) for c in searched}))
        if "form" in pred.columns and pred["form"].nunique() > 1:
            out["by_form"] = {str(f): {"n": int(len(g)), "within_5m": float((g["xy_err_m"] < 5).mean()),
                                       "localized_share": float(g["localized"].mean())}
                              for f, g in pred.groupby("form")}
    b = m.backend
    out.update({"search": (b.config if m.kind == "aoi" else b.locate_config).as_dict(),
                "camera": [camera.width, camera.height, camera.fov_deg],
                "searched": [c for c, on in (("z", height), ("roll_deg", roll), ("fov_deg", fov_range is not None))
                             if on]})
    if m.kind == "index":
        cal = b.calibration
        out.update({"index": str(m.path), "threshold": cal.threshold, "calibrated": cal.fitted})
    else:
        out.update({"run": str(b.run_dir), "refine": b.refine, "after_candidates": b.locate_config.as_dict()})
    return out


def _finish(out: Path, pred: Any, metrics: dict[str, Any]) -> None:
    """The whole outputs at the end: ``predictions.parquet``, ``metrics.json``; the parts removed."""
    import shutil

    from citygeo.io import atomic_path

    with atomic_path(out / "predictions.parquet") as tmp:
        write_geoparquet(pred, tmp)
    write_json(out / METRICS, metrics)
    shutil.rmtree(out / PARTS, ignore_errors=True)
    (out / PROGRESS).unlink(missing_ok=True)  # complete: nothing to resume


@restores_torch_threads
def localize_dataset(run_dir: str | Path, queries_dir: str | Path, out_dir: str | Path | None = None, *,
                     aoi_dir: str | Path | None = None, refine: str = "local", seeds: int | None = None,
                     split: str | None = None, limit: int | None = None, config: SearchConfig | None = None,
                     device: str = "cpu", progress: bool = True, localizer: Localizer | None = None
                     ) -> dict[str, Any]:
    """Localize every valid view of a query dataset in a run's AOI: :func:`locate_dataset` over the run's map.

    Parameters
    ----------
    run_dir : str or Path
        The training run (``citygeo train``).
    queries_dir : str or Path
        The query dataset (``citygeo render``, ``render --poses``, ``citygeo corrupt``).
    out_dir : str or Path, optional
        Where to write ``predictions.parquet`` (GeoParquet) and ``metrics.json`` (built aside and moved into
        place); nothing is written without it.
    aoi_dir : str or Path, optional
        The AOI bundle to search in (default: the run's own).
    refine : {"local", "none"}
        ``local``: render-and-compare search around the seeds; ``none``: the network's answer alone.
    seeds : int, optional
        Retrieval seeds besides the network's answer (default: the search config's).
    split : str, optional
        For a grid dataset: ``train`` or ``test`` (default ``test``, the mid-points).
    limit : int, optional
        Only this many queries, spread over the set.
    config : SearchConfig, optional
        The search schedule (see :func:`locate.search_preset`).
    device : str
        The network's device.
    progress : bool
        Show a progress bar (it switches itself off where stderr is not a terminal).
    localizer : Localizer, optional
        A localizer already built (the network and retrieval database load once across calls).

    Returns
    -------
    dict
        ``metrics`` (``n``, within 1 / 2 / 5 m, median errors, ms per query, ``network``: the same for the
        network alone, and the paper's measures for a grid split), ``predictions`` (a GeoDataFrame, the table
        written), ``located`` (:class:`locate.api.Located` per query) and ``answers`` (their engine results).

    Raises
    ------
    CityGeoError
        A missing run, AOI or dataset, an AOI other than the run's, no valid queries, a bad split or limit, a
        query table with missing or non-finite poses, or an output folder that is not a locate output.
    """
    from locate.api import open_map

    if seeds is not None and seeds < 0:
        raise CityGeoError(f"--seeds {seeds}: must be 0 or more")
    cfg = replace(config or SearchConfig())
    if seeds is not None:
        cfg.seeds = int(seeds)
    if localizer is None:
        ds = open_dataset(queries_dir)
        localizer = Localizer(run_dir, aoi_dir, camera=dataset_camera(ds), refine=refine, config=cfg, device=device)
    m = open_map(run_dir, backend=localizer)
    c = localizer.config
    res = locate_dataset(m, queries_dir, out_dir, split=split, limit=limit, fov_range=c.fov_range, roll=c.roll,
                         height=c.height, score=c.score, progress=progress)
    res["answers"] = [a.result for a in res["located"]]
    return res


def localize_index_dataset(index_dir: str | Path, queries_dir: str | Path, out_dir: str | Path | None = None, *,
                           prior: Prior | None = None, radius: float | None = None, no_prior: bool = False,
                           limit: int | None = None, config: Any = None, progress: bool = False,
                           localizer: Any = None, **flags: Any) -> dict[str, Any]:
    """Locate every valid view of ``queries_dir`` over the index (:func:`locate.run.locate_dataset`); returns
    ``{"metrics", "predictions", "located"}`` and writes them to ``out_dir`` when given. ``flags``: the camera
    unknowns (``fov_range``, ``roll``, ``height``, ``score``)."""
    from locate.api import open_map
    from locate.index.citywide import CityLocalizer

    if localizer is None:
        localizer = CityLocalizer(index_dir, camera=dataset_camera(open_dataset(queries_dir)), config=config)
    m = open_map(index_dir, backend=localizer)
    return locate_dataset(m, queries_dir, out_dir, prior=prior, radius=radius, no_prior=no_prior, limit=limit,
                          progress=progress, **flags)


def searched_columns(config: SearchConfig) -> tuple[str, ...]:
    """The camera columns a search estimates (``z``, ``roll_deg``, ``fov_deg``)."""
    on = {"z": config.height, "roll_deg": config.roll, "fov_deg": config.fov_range is not None}
    return tuple(c for c, v in on.items() if v)


def extra_truth(queries: pd.DataFrame, camera: Any, searched: tuple[str, ...]) -> dict[str, np.ndarray]:
    """The true height, roll and field of view of the queries, where known (a pose table's columns; roll 0
    and the dataset camera's field of view where the table has none)."""
    out: dict[str, np.ndarray] = {}
    n = len(queries)
    for col in searched:
        if col in queries.columns:
            out[col] = queries[col].to_numpy(np.float64)
        elif col == "roll_deg":
            out[col] = np.zeros(n)
        elif col == "fov_deg":
            out[col] = np.full(n, float(camera.fov_deg))
    return out


def camera_errors(true: dict[str, np.ndarray], pred: dict[str, np.ndarray]) -> dict[str, float]:
    """Median absolute errors of the searched camera columns: ``z_err_median_m``, ``roll_err_median_deg``,
    ``fov_err_median_deg``."""
    names = {"z": "z_err_median_m", "roll_deg": "roll_err_median_deg", "fov_deg": "fov_err_median_deg"}
    return {names[c]: float(np.median(np.abs(pred[c] - true[c]))) for c in pred if c in true and len(true[c])}


def label_queries(ds: LeanDataset, views: np.ndarray) -> tuple[np.ndarray, ...]:
    """Edges, faces, sky and unknown (n, h, w) uint8 of a dataset's label maps (``labels`` in the label set its
    render.json names), as a photo's label map gives them (:func:`render.query_images.masks_from_roles`)."""
    table = (ds.meta.get("labels") or {}).get("roles")
    if not isinstance(table, dict):
        raise CityGeoError(f"{ds.root}: the store has label maps but render.json names no label set (labels.roles)")
    ls = LabelSet(str(ds.meta["labels"].get("label_set", "dataset")),
                  {int(i): ROLES.index(r) for r in ROLES for i in table.get(r, [])})
    labels = ds.read("labels", views)
    out = [np.zeros(labels.shape, np.uint8) for _ in range(4)]
    h, w = labels.shape[1:]
    fit = plan_fit((w, h), (w, h))
    for i in range(len(views)):
        m = masks_from_roles(roles_of(labels[i], ls, f"{ds.root} view {views[i]}"), fit)
        out[0][i], out[1][i], out[2][i] = m.edges, m.faces, m.sky
        if m.unknown is not None:
            out[3][i] = m.unknown
    return tuple(out)


def depth_sky(ds: LeanDataset, views: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Sky (n, h, w) uint8 of rendered views: depth at the far value and not a face."""
    if not ds.has("depth"):
        raise CityGeoError(f"{ds.root}: --score silhouette needs the sky: a dataset with depth images or label maps")
    return ((ds.read("depth", views) >= DEPTH_MAX) & (faces == 0)).astype(np.uint8)


def is_locate_output(folder: Path) -> bool:
    """A locate output made before output markers: metrics.json of a localization, and no run config."""
    m = read_json(Path(folder) / "metrics.json", missing_ok=True)
    run_config = (Path(folder) / "config.json").exists()
    return isinstance(m, dict) and {"refine", "queries", "run"} <= set(m) and not run_config


LOCATE_KIND = OutputKind("locate", "a locate output", ("predictions.parquet", "predictions.gpkg", METRICS,
                                                      *LOCATE_FIGURES, PARTS, PROGRESS), legacy=is_locate_output)
"""The output rule's kind of a ``citygeo locate`` folder (:mod:`citygeo.io`)."""


def _check_out(out: Path, inputs: list[Any] | tuple[Any, ...] = ()) -> Path:
    return check_output_dir(out, LOCATE_KIND, inputs)


def write_outputs(out_dir: str | Path, predictions: Any, metrics: dict[str, Any],
                  inputs: list[Any] | tuple[Any, ...] = ()) -> Path:
    """Write a localization's outputs: ``predictions.parquet`` (GeoParquet) and ``metrics.json``.

    Parameters
    ----------
    out_dir : str or Path
        The output folder, replaced whole (built aside and moved into place; the output rule of
        :mod:`citygeo.io`: never onto or around ``inputs``, never a folder that is not a locate output).
    predictions : geopandas.GeoDataFrame
        The prediction table (:func:`citygeo.geoparquet.prediction_frame`'s: points at the answers, lat/lon,
        headings).
    metrics : dict
        The measures (:func:`locate_metrics` and the run's settings).
    inputs : list or tuple
        The paths the outputs must not land on or around (the run, the queries, the AOI).

    Returns
    -------
    Path
        The folder written.

    Raises
    ------
    CityGeoError
        ``out_dir`` is a file, an input, or a folder that is not a locate output.
    """
    out = Path(out_dir)
    with output_dir(out, LOCATE_KIND, inputs) as tmp:
        write_geoparquet(predictions, tmp / "predictions.parquet")
        write_json(tmp / METRICS, metrics)
    return out
