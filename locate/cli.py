"""Arguments and entry point of ``citygeo locate`` (import-light: torch and Mitsuba load when it runs).

* ``citygeo locate RUN QUERIES -o OUT [--aoi AOI] [--refine none|local] [--seeds K] [--split S] [--limit N]
  [--height]``: every valid view of the query dataset QUERIES (``citygeo render``, ``render --poses``,
  ``citygeo corrupt``) → ``OUT/predictions.parquet`` and ``OUT/metrics.json`` (see :mod:`locate.run`).
* ``citygeo locate RUN --edges E --faces F | --labels L --label-set S [--photo IMG.jpg] [--fov DEG |
  --fov-range A:B] [--fit auto|crop|pad] [--lines] [--depth D.png] [--aoi AOI]``: one query from image
  files of any size and PNG/JPEG mode (:mod:`locate.photo.query`) → JSON with x, y (model CRS), lat, lon,
  heading_deg (clockwise from north), yaw_deg (counter-clockwise from east), pitch_deg, score, the
  query image's fit and field of view under ``image``, ``crs`` (the CRS of x, y: ``EPSG:25833``), the same
  position keys for the network's answer under ``prior``, and ``pred_z`` / ``pred_roll_deg`` / ``pred_fov_deg``
  where searched.
* ``--format gpkg``: ``OUT/predictions.gpkg`` too (a GeoPackage of the same table).
* ``--plot [FILE]``: the localization figure (:mod:`locate.plots`: the query, the best hypothesis, the score
  landscape with truth, network and answer): of the query of median error, ``OUT/locate.photo.png`` by default, for a
  dataset; of the query, ``<edges or labels image>_located.png`` beside it by default, for image files.
  ``--format png|pdf|svg`` sets its file format (and implies ``--plot``); ``--format`` is repeatable
  (``--format pdf --format gpkg``).
* ``--json``: the dataset form prints its result (paths and metrics) as one JSON object on stdout (the text
  summary goes to stderr); the single-query form always prints its answer, one JSON object, on stdout.

* ``citygeo locate INDEX ...``: over a localization index, with optional priors (:mod:`locate.index.cli`).

Camera unknowns, for both forms: ``--height`` (the camera height), ``--roll`` (within ±10°), ``--fov-range
A:B`` (the horizontal field of view); ``--score lean|silhouette`` (default: silhouette for label maps,
lean for lean images).
"""

from __future__ import annotations

import argparse
import json
import logging
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

from citygeo.checks import arg_int, arg_range
from citygeo.cliargs import add_common_arguments, add_output_argument, emit, show_progress
from citygeo.errors import CityGeoError
from citygeo.figures import FORMATS, figure_path
from citygeo.geoparquet import gpkg_beside
from citygeo.index_meta import is_index_dir
from citygeo.io import add_to_marker, check_output_file
from learn.runs import read_config
from locate.index.cli import add_prior_arguments, check_no_index_flags, run_locate_index
from locate.localizer import Localizer, answer_position, run_camera
from locate.measures import summary_line
from locate.photo.png import read_png
from locate.photo.query import build_query, parse_fov_range, query_info
from locate.plots import LOCATE_FILE, figure_from_outputs, locate_figure
from locate.run import METRICS, localize_dataset
from locate.search import REFINE, SCORES, SEARCH_PRESETS, SearchConfig, search_preset
from render.query_images import FITS

TABLE_FORMATS = ("parquet", "gpkg")
logger = logging.getLogger("citygeo")


def add_locate_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("run_dir", metavar="RUN", type=Path,
                   help="training run folder (from `citygeo train`) or localization index (from `citygeo index`)")
    p.add_argument("queries", metavar="QUERIES", nargs="?", default=None, type=Path,
                   help="query dataset folder (from `citygeo render [--poses]` or `citygeo corrupt`)")
    add_output_argument(p, "folder for predictions.parquet and metrics.json (with QUERIES)", default=None,
                        metavar="OUT")
    p.add_argument("--aoi", default=None, metavar="AOI", type=Path, help="AOI bundle (default: the run's own)")
    p.add_argument("--refine", choices=REFINE, default="local",
                   help="local: render-and-compare search around the seeds (default); none: the network alone")
    p.add_argument("--seeds", type=arg_int(0), default=None, metavar="K",
                   help=f"retrieval seeds besides the network's answer (0: refine that alone; default "
                        f"{SearchConfig().seeds}; {SEARCH_PRESETS['fast']['seeds']} with --search fast)")
    p.add_argument("--search", choices=tuple(SEARCH_PRESETS), default="default",
                   help=f"search schedule: {', '.join(SEARCH_PRESETS)} (fast: about a third of the hypotheses; "
                        "locate.search.SEARCH_PRESETS)")
    p.add_argument("--split", default=None, help="for a grid dataset: train or test (default test, the mid-points)")
    p.add_argument("--limit", type=arg_int(1), default=None, metavar="N", help="only N queries spread over the set")
    p.add_argument("--height", action="store_true", help="search the camera height too (a fifth dimension)")
    p.add_argument("--device", default="cpu", help="network device (default cpu)")
    p.add_argument("--format", action="append", choices=(*TABLE_FORMATS, *FORMATS), default=None, metavar="FORMAT",
                   help="gpkg: also write OUT/predictions.parquet as a GeoPackage (OUT/predictions.gpkg); png, pdf or "
                        "svg: the figure's file format (implies --plot); repeatable (default: parquet, png)")
    p.add_argument("--plot", nargs="?", const=True, default=None, metavar="FILE", type=Path,
                   help="draw the localization figure: the query (of median error for a dataset), the best "
                        "hypothesis and the score landscape (default FILE: OUT/locate.photo.png; for image files "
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
    one.add_argument("--fit", choices=FITS, default="auto",
                     help="to the run's aspect: auto (crop a wider image, pad a taller one with unknown), crop, pad")
    one.add_argument("--depth", default=None, metavar="D.png", type=Path,
                     help="depth image (16-bit, the store's encoding, the run's size)")
    one.add_argument("--fov", type=arg_range(0, 180, lo_open=True, hi_open=True), default=None, metavar="DEG",
                     help="the query image's horizontal field of view (default: --photo's EXIF, else the run's)")
    add_prior_arguments(p)


def run_locate(args: argparse.Namespace) -> int:
    formats = list(args.format or [])
    figure = sorted({f for f in formats if f in FORMATS})
    if len(figure) > 1:
        raise CityGeoError(f"--format {' and '.join(figure)}: the figure is one file; give one of png, pdf, svg "
                           "(and gpkg, if wanted)")
    fmt = figure[0] if figure else None
    if is_index_dir(args.run_dir):
        return run_locate_index(args, gpkg="gpkg" in formats, plot=_plot_path(args.plot, fmt, Path(args.output or
                                                                              ".") / "locate"))
    check_no_index_flags(args)
    files = [args.edges, args.faces, args.depth, args.labels]
    if any(f is not None for f in files):
        if args.queries is not None:
            raise CityGeoError("give either a QUERIES dataset or image files (--edges/--faces), not both")
        if "gpkg" in formats:
            raise CityGeoError("--format gpkg is for a QUERIES dataset's predictions; the single-query form "
                               "prints JSON")
        image = Path(args.edges or args.labels or args.faces)
        plot = _plot_path(args.plot, fmt, image.with_name(f"{image.name.split('.')[0]}_located"))
        if plot is not None:
            plot = check_output_file(plot, LOCATE_FILE, [p for p in files if p is not None])
        answer = locate_files(args, plot)
        print(json.dumps(answer))  # the answer is data: on stdout, with or without --json
        if plot is not None:
            logger.info(f"locate: wrote {answer['figure']}")
        return 0
    if args.queries is None:
        raise CityGeoError("nothing to localize: give a QUERIES dataset folder, or --edges E.png --faces F.png, or "
                           "--labels L.png --label-set S")
    for flag in ("photo", "label_set", "fov"):
        if getattr(args, flag) is not None:
            raise CityGeoError(f"--{flag.replace('_', '-')} is for one query from image files, not a QUERIES dataset")
    if args.output is None:
        raise CityGeoError("-o OUT is required with a QUERIES dataset")
    out = Path(args.output)
    plot = _plot_path(args.plot, fmt, out / "locate")
    if plot is not None and args.plot not in (None, True):  # a file of the user's: ours to replace, or new
        plot = check_output_file(plot, LOCATE_FILE, [args.run_dir, args.queries, out])
    cfg = _search(args)
    res = localize_dataset(args.run_dir, args.queries, out, aoi_dir=args.aoi, refine=args.refine,
                           split=args.split, limit=args.limit, config=cfg, device=args.device,
                           progress=show_progress(args))
    result: dict[str, Any] = {"predictions": str(out / "predictions.parquet"), "metrics_json": str(out / METRICS),
                              "metrics": res["metrics"]}
    if "gpkg" in formats:
        from render.store import dataset_camera, open_dataset

        fov = float(dataset_camera(open_dataset(args.queries)).fov_deg)
        result["gpkg"] = str(gpkg_beside(out / "predictions.parquet", fov))
    if plot is not None:
        aoi_dir = args.aoi or read_config(args.run_dir).get("aoi_dir")
        result["figure"] = str(figure_from_outputs(aoi_dir, args.queries, out, plot))
        if plot.parent.resolve() == out.resolve():
            add_to_marker(out, [plot.name])
    emit(args, result, summary_line(res["metrics"]) + f"\nlocate: wrote {out / 'predictions.parquet'} and "
         f"{METRICS}" + (f"\nlocate: wrote {result['figure']}" if plot is not None else ""))
    return 0


def _plot_path(plot: Path | bool | None, fmt: str | None, default: Path) -> Path | None:
    """The figure file of ``--plot [FILE]`` and a figure ``--format`` (which implies ``--plot``), or None."""
    if plot is None and fmt is None:
        return None
    return figure_path(default if plot in (None, True) else plot, fmt)


def _search(args: argparse.Namespace, fov_range: tuple[float, float] | None = None) -> SearchConfig:
    extra: dict[str, Any] = {"height": bool(args.height), "roll": bool(args.roll), "score": args.score}
    if args.fov_range is not None:
        extra["fov_range"] = fov_range or parse_fov_range(args.fov_range)
    if args.seeds is not None:
        extra["seeds"] = args.seeds
    return search_preset(args.search, **extra)


def locate_files(args: argparse.Namespace, plot: Path | None = None) -> dict[str, Any]:
    """The single-query form (see the module doc); ``plot``: draw the localization figure there."""
    if args.output is not None:
        raise CityGeoError("-o is for a QUERIES dataset; the single-query form prints JSON")
    base = run_camera(read_config(args.run_dir))
    size = (base.width, base.height)
    query = build_query(camera_size=size, run_fov=base.fov_deg, edges=args.edges, faces=args.faces,
                        labels=args.labels, label_set_name=args.label_set, photo=args.photo, fov=args.fov,
                        fov_range=args.fov_range, fit=args.fit, lines=bool(args.lines))
    camera = replace(base, fov_deg=query.camera_fov(base.fov_deg))
    loc = Localizer(args.run_dir, args.aoi, camera=camera, refine=args.refine,
                    config=_search(args, query.fov_range), device=args.device)
    if args.depth is not None and "depth" not in loc.channels:
        raise CityGeoError(f"--depth: the run was trained on {'+'.join(loc.channels)}, not on depth images")
    if "depth" in loc.channels and args.depth is None:
        raise CityGeoError(f"the run needs --depth (it was trained on {'+'.join(loc.channels)})")
    m = query.masks
    imgs: dict[str, np.ndarray] = {"edges": m.edges, "faces": m.faces}
    if args.depth is not None:
        imgs["depth"] = read_png(args.depth, "depth", size)
    if m.unknown is not None:
        imgs["unknown"] = m.unknown
    if m.sky is not None:
        imgs["sky"] = m.sky
    prior, ans = loc.localize_view(imgs)
    pose, score = ans.pose, ans.score
    out: dict[str, Any] = answer_position(loc, prior, ans)
    cfg = loc.config
    if cfg.height:
        out["pred_z"] = float(pose[4])
    if cfg.roll:
        out["pred_roll_deg"] = float(pose[5])
    if cfg.fov_range is not None:
        out["pred_fov_deg"] = query.fit.source_fov(float(pose[6]))  # of the image as given
        out["pred_fov_fitted_deg"] = float(pose[6])
    out["image"] = query_info(query, base.fov_deg)
    out["score_mode"] = loc.search.score_mode(m.sky) if loc.refine == "local" else None
    if plot is not None:
        title = "query: " + (f"score {score:.3f}" if np.isfinite(score) else "the network's answer")
        out["figure"] = str(locate_figure(loc.search, m.edges, m.faces, np.asarray(pose, float), plot,
                                          prior=np.asarray(prior[:4], float), title=title, unknown=m.unknown,
                                          sky=m.sky))
    return out
