"""Arguments and entry point of ``citygeo locate`` (import-light: torch and Mitsuba load when it runs).

* ``citygeo locate RUN QUERIES -o OUT [--aoi AOI] [--refine none|local] [--seeds K] [--split S] [--limit N]
  [--height]``: every valid view of the query dataset QUERIES (``citygeo render``, ``render --poses``,
  ``citygeo corrupt``) → ``OUT/predictions.parquet`` and ``OUT/metrics.json`` (see :mod:`locate.run`).
* ``citygeo locate RUN --edges E.png --faces F.png [--depth D.png] [--aoi AOI] [--fov F]``: one query from
  image files (8-bit single-channel PNGs, non-zero = edge / building face; depth a 16-bit PNG in the
  store's encoding) → JSON with x, y (model CRS), lat, lon, heading_deg (clockwise from north), yaw_deg
  (counter-clockwise from east), pitch_deg, ``crs`` (the CRS of x, y: ``EPSG:25833``), score, and the same
  position keys for the network's answer under ``prior``.
* ``--format gpkg``: ``OUT/predictions.gpkg`` too (a GeoPackage of the same table).
* ``--plot [FILE]``: the localization figure (:mod:`locate.plots`: the query, the best hypothesis, the score
  landscape with truth, network and answer): of the query of median error, ``OUT/locate.png`` by default, for a
  dataset; of the query, ``<edges image>_located.png`` by default, for image files. ``--format png|pdf|svg``
  sets its file format (and implies ``--plot``); ``--format`` is repeatable (``--format pdf --format gpkg``).
* ``--json``: the dataset form prints its metrics as one JSON object on stdout (the text summary goes to stderr);
  the single-query form always prints its answer, one JSON object, on stdout (the answer is data).
"""

from __future__ import annotations

import argparse
import json
import logging
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
from PIL import Image, UnidentifiedImageError

from citygeo.checks import arg_int, arg_range
from citygeo.cliargs import add_common_arguments, add_output_argument, emit, show_progress
from citygeo.errors import CityGeoError
from citygeo.figures import FORMATS, figure_path
from citygeo.geoparquet import gpkg_beside
from learn.runs import read_config
from locate.localizer import Localizer, localize_images, run_camera
from locate.measures import summary_line
from locate.plots import figure_from_outputs, locate_figure
from locate.run import METRICS, localize_dataset
from locate.search import REFINE, SEARCH_PRESETS, SearchConfig, search_preset

TABLE_FORMATS = ("parquet", "gpkg")
logger = logging.getLogger("citygeo")


def add_locate_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("run_dir", metavar="RUN", type=Path, help="training run folder (from `citygeo train`)")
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
                        "hypothesis and the score landscape (default FILE: OUT/locate.png; for image files "
                        "<edges>_located.png beside the edges image)")
    p.add_argument("--json", action="store_true",
                   help="print the metrics as one JSON object on stdout (the single-query form always prints its "
                        "answer as JSON)")
    add_common_arguments(p)
    one = p.add_argument_group("one query from image files")
    one.add_argument("--edges", default=None, metavar="E.png", type=Path, help="edges image (8-bit, non-zero = edge)")
    one.add_argument("--faces", default=None, metavar="F.png", type=Path,
                     help="faces image (8-bit, non-zero = building)")
    one.add_argument("--depth", default=None, metavar="D.png", type=Path,
                     help="depth image (16-bit, the store's encoding)")
    one.add_argument("--fov", type=arg_range(0, 180, lo_open=True, hi_open=True), default=None, metavar="DEG",
                     help="the query's horizontal field of view (default: the run's dataset's)")


def run_locate(args: argparse.Namespace) -> int:
    formats = list(args.format or [])
    figure = sorted({f for f in formats if f in FORMATS})
    if len(figure) > 1:
        raise CityGeoError(f"--format {' and '.join(figure)}: the figure is one file; give one of png, pdf, svg "
                           "(and gpkg, if wanted)")
    fmt = figure[0] if figure else None
    files = [args.edges, args.faces, args.depth]
    if any(f is not None for f in files):
        if args.queries is not None:
            raise CityGeoError("give either a QUERIES dataset or image files (--edges/--faces), not both")
        if "gpkg" in formats:
            raise CityGeoError("--format gpkg is for a QUERIES dataset's predictions; the single-query form "
                               "prints JSON")
        plot = _plot_path(args.plot, fmt, Path(args.edges or args.faces).with_name(
            f"{Path(args.edges or args.faces).name.split('.')[0]}_located"))
        answer = locate_files(args, plot)
        print(json.dumps(answer))  # the answer is data: on stdout, with or without --json
        if plot is not None:
            logger.info(f"locate: wrote {answer['figure']}")
        return 0
    if args.queries is None:
        raise CityGeoError("nothing to localize: give a QUERIES dataset folder, or --edges E.png --faces F.png")
    if args.output is None:
        raise CityGeoError("-o OUT is required with a QUERIES dataset")
    out = Path(args.output)
    plot = _plot_path(args.plot, fmt, out / "locate")
    cfg = _search(args)
    res = localize_dataset(args.run_dir, args.queries, out, aoi_dir=args.aoi, refine=args.refine,
                           split=args.split, limit=args.limit, config=cfg, device=args.device,
                           progress=show_progress(args))
    result: dict[str, Any] = {"predictions": str(out / "predictions.parquet"), "metrics_json": str(out / METRICS),
                              "metrics": res["metrics"]}
    if "gpkg" in formats:
        result["gpkg"] = str(gpkg_beside(out / "predictions.parquet"))
    if plot is not None:
        aoi_dir = args.aoi or read_config(args.run_dir).get("aoi_dir")
        result["figure"] = str(figure_from_outputs(aoi_dir, args.queries, out, plot))
    emit(args, result, summary_line(res["metrics"]) + f"\nlocate: wrote {out / 'predictions.parquet'} and "
         f"{METRICS}" + (f"\nlocate: wrote {result['figure']}" if plot is not None else ""))
    return 0


def _plot_path(plot: Path | bool | None, fmt: str | None, default: Path) -> Path | None:
    """The figure file of ``--plot [FILE]`` and a figure ``--format`` (which implies ``--plot``), or None."""
    if plot is None and fmt is None:
        return None
    return figure_path(default if plot in (None, True) else plot, fmt)


def _search(args: argparse.Namespace) -> SearchConfig:
    extra: dict[str, Any] = {"height": bool(args.height)}
    if args.seeds is not None:
        extra["seeds"] = args.seeds
    return search_preset(args.search, **extra)


def read_png(path: str, kind: str, size: tuple[int, int]) -> np.ndarray:
    """A query image as (h, w) numpy: edges/faces 0/1 uint8 from an 8-bit single-channel PNG, depth uint16."""
    p = Path(path)
    if not p.is_file():
        raise CityGeoError(f"--{kind} {p}: no such file")
    try:
        with Image.open(p) as im:
            im.load()
            mode, arr = im.mode, np.asarray(im)
    except (UnidentifiedImageError, OSError) as exc:
        raise CityGeoError(f"--{kind} {p}: not a readable image ({exc})") from None
    if arr.ndim != 2:
        raise CityGeoError(f"--{kind} {p}: a {mode} image with {arr.shape[-1]} channels; expected a single-channel "
                           "(grayscale) PNG")
    w, h = size
    if arr.shape != (h, w):
        raise CityGeoError(f"--{kind} {p}: {arr.shape[1]}x{arr.shape[0]} pixels; the run expects {w}x{h}")
    if kind == "depth":
        if arr.dtype not in (np.uint16, np.int32) and mode not in ("I;16", "I"):
            raise CityGeoError(f"--depth {p}: a {mode} image; expected a 16-bit PNG (value / 65535 * depth_far)")
        return np.clip(arr, 0, 65535).astype(np.uint16)
    if arr.dtype != np.uint8 and mode not in ("1", "L", "P"):
        raise CityGeoError(f"--{kind} {p}: a {mode} image; expected an 8-bit single-channel PNG")
    return (arr > 0).astype(np.uint8)


def locate_files(args: argparse.Namespace, plot: Path | None = None) -> dict[str, Any]:
    """The single-query form (see the module doc); ``plot``: draw the localization figure there."""
    if args.output is not None:
        raise CityGeoError("-o is for a QUERIES dataset; the single-query form prints JSON")
    if plot is not None and (args.edges is None or args.faces is None):
        raise CityGeoError("--plot draws the query's edges over its faces: give --edges and --faces")
    camera = None
    if args.fov is not None:
        if not 0 < args.fov < 180:
            raise CityGeoError(f"--fov {args.fov}: must be between 0 and 180")
        camera = replace(run_camera(read_config(args.run_dir)), fov_deg=float(args.fov))
    loc = Localizer(args.run_dir, args.aoi, camera=camera, refine=args.refine, config=_search(args),
                    device=args.device)
    given = {"edges": args.edges, "faces": args.faces, "depth": args.depth}
    for name, path in given.items():
        if path is not None and name not in loc.channels and not (loc.refine == "local" and name in ("edges", "faces")):
            raise CityGeoError(f"--{name}: the run was trained on {'+'.join(loc.channels)}, not on {name} images")
    need = set(loc.channels) | ({"edges", "faces"} if loc.refine == "local" else set())
    missing = [c for c in ("edges", "faces", "depth") if c in need and given[c] is None]
    if missing:
        raise CityGeoError(f"the run needs {' and '.join('--' + m for m in missing)} "
                           f"(it was trained on {'+'.join(loc.channels)}; refinement needs edges and faces)")
    size = (loc.camera.width, loc.camera.height)
    imgs = {c: read_png(p, c, size) for c, p in given.items() if p is not None}
    answer = localize_images(args.run_dir, imgs, localizer=loc)
    if plot is not None:
        pose = [answer[k] for k in ("x", "y", "yaw_deg", "pitch_deg")]
        prior = [answer["prior"][k] for k in ("x", "y", "yaw_deg", "pitch_deg")]
        score = answer["score"]
        title = "query: " + (f"score {score:.3f}" if score is not None else "the network's answer")
        answer["figure"] = str(locate_figure(loc.search, imgs["edges"], imgs["faces"], np.array(pose), plot,
                                             prior=np.array(prior), title=title))
    return answer
