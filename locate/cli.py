"""Arguments and entry point of ``citygeo locate`` (import-light: torch and Mitsuba load when it runs).

One command for every map, MAP being a training run folder (``citygeo train``: an AOI) or a localization index
(``citygeo index``), told apart by its marker; all through :func:`locate.api.open_map` and the one localizer.

* ``citygeo locate MAP QUERIES -o OUT [--limit N] [--split S]``: every valid view of the query dataset QUERIES
  (``citygeo render [--poses]``, ``citygeo corrupt``) → ``OUT/predictions.parquet`` and ``OUT/metrics.json``
  (:func:`locate.run.locate_dataset`: written in parts as it goes, resumed by a rerun with the same flags).
* ``citygeo locate MAP PHOTOS -o OUT [--label-set S] [--fov DEG]``: a folder of photos or label maps, or a
  CSV/Parquet table of image paths (``image``; optional ``gps_lat``, ``gps_lon``, ``gps_radius_m``,
  ``fov_deg``, ``label_set``, ``photo``): one row per image (:func:`locate.run.locate_photos`).
* ``citygeo locate MAP --edges E --faces F | --labels L --label-set S [--photo IMG.jpg] [--fov DEG]
  [--fit auto|crop|pad] [--lines] [--depth D.png]``: one query from image files of any size and PNG/JPEG mode
  (:mod:`locate.photo.query`) → the single-query JSON of :meth:`locate.api.Located.as_json` (x, y, crs,
  lat, lon, heading_deg, yaw_deg, pitch_deg, fov_deg, roll_deg, confidence, localized, reason, alternatives,
  ms; ``network``: an AOI network's own answer; ``prior``: the prior used and its source, a photo's EXIF GPS
  fix unless ``--no-prior``).
* Priors (any map): ``--prior-xy X,Y | --prior LAT,LON [--radius M] [--prior-heading DEG --heading-tol DEG]``
  for every query, else a table's ``gps_*`` columns, else a photo's EXIF fix; ``--no-prior`` ignores them.
* A run folder's own: ``--aoi``, ``--refine``, ``--seeds``, ``--split``, ``--device``; over an index each is
  refused in one line naming it.
* ``--format gpkg``: ``OUT/predictions.gpkg`` too (a GeoPackage of the same table).
* ``--plot [FILE]``: the localization figure (:mod:`locate.plots`: the query, the best hypothesis, the score
  landscape with truth, network and answer): of the query of median error, ``OUT/locate.png`` by default, for a
  dataset; of the query, ``<edges or labels image>_located.png`` beside it by default, for image files.
  ``--format png|pdf|svg`` sets its file format (and implies ``--plot``); ``--format`` is repeatable
  (``--format pdf --format gpkg``).
* ``--json``: the dataset form prints its result (paths and metrics) as one JSON object on stdout (the text
  summary goes to stderr); the single-query form always prints its answer, one JSON object, on stdout.

Camera unknowns, for both forms: ``--height`` (the camera height), ``--roll`` (within ±10°), ``--fov-range
A:B`` (the horizontal field of view); ``--score lean|silhouette`` (default: silhouette for label maps,
lean for lean images).
"""

from __future__ import annotations

import argparse
import json
import logging
from pathlib import Path
from typing import Any

import numpy as np

from citygeo.checks import arg_int, arg_range
from citygeo.cliargs import add_common_arguments, add_output_argument, emit, show_progress
from citygeo.errors import CityGeoError
from citygeo.figures import FORMATS, figure_path
from citygeo.geoparquet import gpkg_beside
from citygeo.io import add_to_marker, check_output_file
from locate.index.cli import add_prior_arguments
from locate.measures import summary_line
from locate.photo.query import parse_fov_range
from locate.plots import LOCATE_FILE
from locate.priors import flag_prior
from locate.run import METRICS
from locate.search import REFINE, SCORES, SEARCH_PRESETS, SearchConfig, search_preset
from render.query_images import FITS

TABLE_FORMATS = ("parquet", "gpkg")
logger = logging.getLogger("citygeo")


def add_locate_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("run_dir", metavar="MAP", type=Path,
                   help="training run folder (from `citygeo train`) or localization index (from `citygeo index`)")
    p.add_argument("queries", metavar="QUERIES", nargs="?", default=None, type=Path,
                   help="query dataset folder (from `citygeo render [--poses]` or `citygeo corrupt`), or PHOTOS: a "
                        "folder of photos or label maps, or a CSV/Parquet table of image paths")
    add_output_argument(p, "folder for predictions.parquet and metrics.json (with QUERIES)", default=None,
                        metavar="OUT")
    p.add_argument("--aoi", default=None, metavar="AOI", type=Path, help="AOI bundle (default: the run's own)")
    p.add_argument("--refine", choices=REFINE, default="local",
                   help="local: render-and-compare search around the seeds (default); none: the network alone")
    p.add_argument("--seeds", type=arg_int(0), default=None, metavar="K",
                   help=f"retrieval seeds besides the network's answer (0: refine that alone; default "
                        f"{SearchConfig().seeds}; {SEARCH_PRESETS['fast']['seeds']} with --search fast)")
    p.add_argument("--search", choices=tuple(SEARCH_PRESETS), default=None,
                   help=f"search schedule: {', '.join(SEARCH_PRESETS)} (fast: about a third of the hypotheses; "
                        "locate.search.SEARCH_PRESETS; default: default in a run's AOI, fast over an index)")
    p.add_argument("--split", default=None, help="for a grid dataset: train or test (default test, the mid-points)")
    p.add_argument("--limit", type=arg_int(1), default=None, metavar="N", help="only N queries spread over the set")
    p.add_argument("--height", action="store_true", help="search the camera height too (a fifth dimension)")
    p.add_argument("--device", default=None, help="a run's network device (default cpu)")
    p.add_argument("--format", action="append", choices=(*TABLE_FORMATS, *FORMATS), default=None, metavar="FORMAT",
                   help="gpkg: also write OUT/predictions.parquet as a GeoPackage (OUT/predictions.gpkg); png, pdf or "
                        "svg: the figure's file format (implies --plot); repeatable (default: parquet, png)")
    p.add_argument("--plot", nargs="?", const=True, default=None, metavar="FILE", type=Path,
                   help="draw the localization figure: the query (of median error for a dataset), the best "
                        "hypothesis, the score landscape and the map (default FILE: OUT/locate.png; for image files "
                        "<edges>_located.png beside the edges image)")
    p.add_argument("--json", action="store_true",
                   help="print the result as one JSON object on stdout (the single-query form always prints its "
                        "answer as JSON)")
    add_common_arguments(p)
    add_camera_search_arguments(p)
    add_photo_arguments(p)


def add_camera_search_arguments(p: argparse.ArgumentParser) -> None:
    """The camera unknowns a search estimates, and the score (both forms of ``citygeo locate``)."""
    p.add_argument("--roll", action="store_true", help="search the camera's roll too, within ±10 degrees")
    p.add_argument("--fov-range", default=None, metavar="A:B",
                   help="search the horizontal field of view between A and B degrees (10 < A < B < 120)")
    p.add_argument("--score", choices=SCORES, default=None,
                   help="lean: edges and faces; silhouette: faces and the building/sky and building/ground "
                        "boundaries (default: silhouette for label maps, lean otherwise)")


def add_photo_arguments(p: argparse.ArgumentParser) -> None:
    """The single-query form's inputs: masks or a label map, the photo and its camera (:mod:`locate.photo.query`)."""
    one = p.add_argument_group("one query from image files (any size; PNG or JPEG; 1-bit, grey, RGB(A), palette)")
    one.add_argument("--edges", default=None, metavar="E.png", type=Path,
                     help="edges mask (bright = edge; binarized at half its largest value)")
    one.add_argument("--faces", default=None, metavar="F.png", type=Path, help="faces mask (bright = building)")
    one.add_argument("--labels", default=None, metavar="L.png", type=Path,
                     help="a segmenter's label map (class ids; PNG) instead of the masks")
    one.add_argument("--label-set", default=None, metavar="SET",
                     help="the label map's classes: cityscapes, cityscapes-train, ade20k, mapillary or MAP.toml")
    one.add_argument("--photo", default=None, metavar="IMG.jpg", type=Path,
                     help="the photo: its EXIF gives the field of view (and --lines its pixels)")
    one.add_argument("--lines", action="store_true",
                     help="add line segments detected in --photo inside the building regions to the edges")
    one.add_argument("--fit", choices=FITS, default=None,
                     help="to the run's aspect: auto (crop a wider image, pad a taller one with unknown), crop, pad")
    one.add_argument("--depth", default=None, metavar="D.png", type=Path,
                     help="depth image (16-bit, the store's encoding, the run's size)")
    one.add_argument("--fov", type=arg_range(0, 180, lo_open=True, hi_open=True), default=None, metavar="DEG",
                     help="the query image's horizontal field of view (default: --photo's EXIF, else the run's)")
    add_prior_arguments(p)


RUN_ONLY = (("--aoi", "aoi", None), ("--refine none", "refine", "local"), ("--seeds", "seeds", None),
            ("--split", "split", None), ("--device", "device", None))
"""A training run's own flags (name, attribute, value when not given): refused over an index."""
FILE_ONLY = (("--photo", "photo"), ("--label-set", "label_set"), ("--fov", "fov"), ("--fit", "fit"),
             ("--lines", "lines"))
"""Flags of image files (one query, or a PHOTOS set): refused with a QUERIES dataset."""


def run_locate(args: argparse.Namespace) -> int:
    """``citygeo locate MAP ...`` (see the module doc)."""
    from locate.api import map_kind

    formats = list(args.format or [])
    figure = sorted({f for f in formats if f in FORMATS})
    if len(figure) > 1:
        raise CityGeoError(f"--format {' and '.join(figure)}: the figure is one file; give one of png, pdf, svg "
                           "(and gpkg, if wanted)")
    fmt = figure[0] if figure else None
    kind = map_kind(args.run_dir)
    if kind == "index":
        for flag, attr, unset in RUN_ONLY:
            if getattr(args, attr) not in (unset, False):
                if attr == "device" and args.device == "cpu":
                    continue
                raise CityGeoError(f"{flag}: applies to a training run folder, not to the index {args.run_dir}")
    files = [args.edges, args.faces, args.depth, args.labels]
    if any(f is not None for f in files):
        if args.queries is not None:
            raise CityGeoError("give either a QUERIES dataset or image files (--edges/--faces), not both")
        return _single(args, fmt, formats)
    if args.queries is None:
        raise CityGeoError("nothing to localize: give a QUERIES dataset folder or a PHOTOS folder or table, or "
                           "--edges E.png --faces F.png, or --labels L.png --label-set S")
    if args.output is None:
        raise CityGeoError("-o OUT is required with a QUERIES dataset or PHOTOS")
    return _many(args, fmt, formats)


def _open(args: argparse.Namespace, camera: Any = None) -> Any:
    from locate.api import map_kind, open_map

    cfg = None
    if map_kind(args.run_dir) == "aoi":
        extra: dict[str, Any] = {}
        if args.seeds is not None:
            extra["seeds"] = args.seeds
        cfg = search_preset(args.search or "default", **extra)
    return open_map(args.run_dir, search=args.search, device=args.device or "cpu", camera=camera, aoi=args.aoi,
                    refine=args.refine, seeds=args.seeds, config=cfg)


def _prior(args: argparse.Namespace, m: Any) -> Any:
    prior = flag_prior(m.meta, prior_xy=args.prior_xy, prior_latlon=args.prior, radius=args.radius,
                       heading=args.prior_heading, heading_tol=args.heading_tol, no_prior=args.no_prior)
    if args.radius is not None and args.no_prior:
        raise CityGeoError("--radius with --no-prior: no prior is used")
    return prior


def _single(args: argparse.Namespace, fmt: str | None, formats: list[str]) -> int:
    """One query from image files: its JSON on stdout (and the figure with ``--plot``)."""
    from locate.plots import located_figure

    if args.output is not None:
        raise CityGeoError("-o is for a QUERIES dataset or PHOTOS; the single-query form prints JSON")
    if "gpkg" in formats:
        raise CityGeoError("--format gpkg is for a QUERIES dataset's predictions; the single-query form prints JSON")
    files = [p for p in (args.edges, args.faces, args.depth, args.labels, args.photo) if p is not None]
    image = Path(args.edges or args.labels or args.faces)
    plot = _plot_path(args.plot, fmt, image.with_name(f"{image.name.split('.')[0]}_located"))
    if plot is not None:
        plot = check_output_file(plot, LOCATE_FILE, files)
    m = _open(args)
    prior = _prior(args, m)
    q = m.query_from_files(edges=args.edges, faces=args.faces, depth=args.depth, labels=args.labels,
                           label_set=args.label_set, photo=args.photo, fov=args.fov, fov_range=args.fov_range,
                           roll=args.roll, height=args.height, fit=args.fit or "auto", lines=bool(args.lines),
                           score=args.score, use_exif_prior=not args.no_prior)
    a = m.locate(q, prior)
    out = a.as_json()
    if plot is not None:
        out["figure"] = str(located_figure(m, a, plot))
    print(json.dumps(out))  # the answer is data: on stdout, with or without --json
    if plot is not None:
        logger.info(f"locate: wrote {out['figure']}")
    return 0


def _many(args: argparse.Namespace, fmt: str | None, formats: list[str]) -> int:
    """A QUERIES dataset or a PHOTOS set: predictions, metrics (and the gpkg, the figure)."""
    from locate.run import is_photo_set, locate_dataset, locate_photos

    out = Path(args.output)
    photos = is_photo_set(args.queries)
    if not photos:
        for flag, attr in FILE_ONLY:
            if getattr(args, attr) not in (None, False):
                raise CityGeoError(f"{flag} is for image files (one query, or a PHOTOS set), not a QUERIES dataset")
    elif args.split is not None:
        raise CityGeoError("--split is for a grid dataset, not for PHOTOS")
    plot = _plot_path(args.plot, fmt, out / "locate")
    if plot is not None and args.plot not in (None, True):  # a file of the user's: ours to replace, or new
        plot = check_output_file(plot, LOCATE_FILE, [args.run_dir, args.queries, out])
    camera = None
    if not photos:
        from render.store import dataset_camera, open_dataset

        camera = dataset_camera(open_dataset(args.queries))
    m = _open(args, camera)
    prior = _prior(args, m)
    fov_range = parse_fov_range(args.fov_range) if args.fov_range is not None else None
    common = {"limit": args.limit, "prior": prior, "radius": args.radius, "no_prior": args.no_prior,
              "fov_range": fov_range, "roll": bool(args.roll), "height": bool(args.height), "score": args.score,
              "progress": show_progress(args)}
    if photos:
        res = locate_photos(m, args.queries, out, label_set=args.label_set, fov=args.fov, fit=args.fit or "auto",
                            lines=bool(args.lines), **common)
    else:
        res = locate_dataset(m, args.queries, out, split=args.split, **common)
    result: dict[str, Any] = {"predictions": str(out / "predictions.parquet"), "metrics_json": str(out / METRICS),
                              "metrics": res["metrics"]}
    if "gpkg" in formats:
        result["gpkg"] = str(gpkg_beside(out / "predictions.parquet", (camera or m.camera).fov_deg))
    if plot is not None:
        result["figure"] = str(_dataset_figure(m, args.queries, res, plot, photos))
        if plot.parent.resolve() == out.resolve():
            add_to_marker(out, [plot.name])
    emit(args, result, summary_line(res["metrics"]) + f"\nlocate: wrote {out / 'predictions.parquet'} and "
         f"{METRICS}" + (f"\nlocate: wrote {result['figure']}" if plot is not None else ""))
    return 0


def _dataset_figure(m: Any, queries: Path, res: dict[str, Any], plot: Path, photos: bool) -> Path:
    """The figure of the query of median error (the first answered one without truth)."""
    from locate.plots import located_figure
    from locate.run import relocate

    pred = res["predictions"]
    answered = pred[np.isfinite(pred["pred_x"].to_numpy(np.float64))]
    if len(answered) == 0:
        raise CityGeoError(f"--plot: no query of {queries} was answered; nothing to draw")
    if "xy_err_m" in answered.columns:
        row = answered.iloc[int(np.argsort(answered["xy_err_m"].to_numpy())[len(answered) // 2])]
    else:
        row = answered.iloc[0]
    a = next((x for x in res["located"] if x.query is not None and x.query.name == str(row["view"])), None)
    if a is None:  # resumed from parts: located again
        a = relocate(m, queries, row, res)
    truth = row[["x", "y", "yaw_deg", "pitch_deg"]].to_numpy(float) if "xy_err_m" in row.index else None
    err = f", error {row['xy_err_m']:.2f} m" if truth is not None else ""
    score = f"score {row['score']:.3f}" if np.isfinite(row["score"]) else "no score"
    return located_figure(m, a, plot, truth=truth, title=f"view {row['view']}: {score}{err}")


def _plot_path(plot: Path | bool | None, fmt: str | None, default: Path) -> Path | None:
    """The figure file of ``--plot [FILE]`` and a figure ``--format`` (which implies ``--plot``), or None."""
    if plot is None and fmt is None:
        return None
    return figure_path(default if plot in (None, True) else plot, fmt)
