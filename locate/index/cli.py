"""``citygeo index`` and the index forms of ``citygeo locate`` (kept apart from :mod:`locate.cli`'s AOI forms).

* ``citygeo index SOURCE... -o INDEX [--bbox X0,Y0,X1,Y1 | --bbox-wgs84 W,S,E,N] [--crs] [--tile M] [--step M]
  [--yaw-step D] [--pitch A:B:S] [--size WxH] [--fov DEG] [--dask local:N | --scheduler ADDR] [--preset NAME]
  [-q]``: :func:`locate.index.build_index`;
* ``citygeo locate INDEX QUERIES -o OUT [--prior-xy X,Y | --prior LAT,LON] [--radius M] [--prior-heading DEG
  --heading-tol DEG] [--no-prior] [--limit N]``: :func:`locate.index.run.localize_index_dataset`;
* ``citygeo locate INDEX --edges E.png --faces F.png [prior flags]``: one query, JSON with its CRS.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

import numpy as np

from citygeo.angles import heading_from_yaw
from citygeo.checks import arg_int, arg_positive, arg_range
from citygeo.cliargs import add_common_arguments, add_output_argument, emit, show_progress
from citygeo.crs import to_wgs84
from citygeo.errors import CityGeoError
from citygeo.index_meta import index_crs, read_index
from citygeo.settings import parse_range
from citygeo.tiles import parse_bbox
from locate.index.build import build_index
from locate.index.settings import INDEX_PRESETS, index_preset
from locate.priors import flag_prior


def add_index_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("sources", nargs="+", type=Path, help="city model files (any format citygeo reads)")
    add_output_argument(p, "index folder to write (index.json, tiles, views, descriptor, database)", metavar="INDEX")
    where = p.add_mutually_exclusive_group()
    where.add_argument("--bbox", metavar="X0,Y0,X1,Y1", help="area to index, in the model CRS (default: the "
                       "sources' whole extent)")
    where.add_argument("--bbox-wgs84", metavar="W,S,E,N", help="area to index, in WGS84 degrees (lon,lat,lon,lat)")
    p.add_argument("--crs", help="CRS of the sources where they declare none; also the CRS for OSM extrusion")
    p.add_argument("--preset", choices=sorted(INDEX_PRESETS), default="default",
                   help="settings: default (city-wide: 5 m, 30°, pitch 0°, 10°, 80x60), demo (small and quick), paper")
    p.add_argument("--tile", type=arg_positive, default=None, metavar="M", help="tile size in metres (preset: 250)")
    p.add_argument("--margin", type=arg_positive, default=None, metavar="M",
                   help="buildings kept around each tile, in metres (preset: 150): views are complete up to it")
    p.add_argument("--step", type=arg_positive, default=None, metavar="M", help="grid step in metres (preset: 5)")
    p.add_argument("--yaw-step", type=arg_positive, default=None, metavar="D", help="yaw step in degrees (preset: 30)")
    p.add_argument("--pitch", default=None, metavar="A:B:S", help="pitch values, e.g. 0:12:6 (preset)")
    p.add_argument("--size", default=None, metavar="WxH",
                   help="query camera size (preset 80x60); the index's views are rendered at half of it")
    p.add_argument("--fov", type=arg_range(0, 180, lo_open=True, hi_open=True), default=None, metavar="DEG",
                   help="horizontal field of view (preset 60)")
    p.add_argument("--steps", type=arg_int(1), default=None, metavar="N", help="descriptor training steps (preset)")
    p.add_argument("--calibration", type=arg_int(8), default=None, metavar="N",
                   help="held-out queries that calibrate the confidence (preset)")
    dist = p.add_mutually_exclusive_group()
    dist.add_argument("--dask", default=None, metavar="local:N", help="render the views on N local Dask workers")
    dist.add_argument("--scheduler", default=None, metavar="ADDR", help="render on a running Dask scheduler's workers")
    add_common_arguments(p)


def run_index(args: argparse.Namespace) -> int:
    from render.camera import parse_image_size_px

    s = index_preset(args.preset, tile=args.tile, margin=args.margin, step=args.step, yaw_step=args.yaw_step,
                     pitch=parse_range(args.pitch) if args.pitch else None,
                     size=parse_image_size_px(args.size) if args.size else None, fov_deg=args.fov, steps=args.steps,
                     calibration_queries=args.calibration)
    meta = build_index(args.sources, args.output, bbox=parse_bbox(args.bbox) if args.bbox else None,
                       bbox_wgs84=parse_bbox(args.bbox_wgs84, "--bbox-wgs84") if args.bbox_wgs84 else None,
                       crs=args.crs, preset=args.preset, settings=s, dask=args.dask, scheduler=args.scheduler,
                       progress=show_progress(args))
    c, conf = meta["counts"], meta.get("confidence") or {}
    summary = {"index": str(args.output), "tiles": c["tiles"], "views": c["valid_views"],
               "descriptors": c["descriptors"], "build_seconds": meta["build_seconds"],
               "peak_memory_mb": meta["peak_memory_mb"], "threshold": conf.get("threshold"),
               "calibration_precision_5m": conf.get("precision_5m")}
    emit(args, summary, f"index {args.output}: {c['tiles']} tiles, {c['valid_views']} valid views, "
         f"{c['descriptors']} descriptors in {meta['build_seconds']:.0f} s (peak memory "
         f"{meta['peak_memory_mb']:.0f} MB); confidence threshold {conf.get('threshold')}, calibration precision "
         f"within 5 m {conf.get('precision_5m')}")
    return 0


def add_prior_arguments(p: argparse.ArgumentParser) -> None:
    """The prior flags of ``citygeo locate INDEX`` (see :mod:`locate.priors`)."""
    g = p.add_argument_group("over an index (citygeo index): a GPS prior")
    g.add_argument("--prior-xy", default=None, metavar="X,Y", help="prior position in the index's CRS")
    g.add_argument("--prior", default=None, metavar="LAT,LON", help="prior position in WGS84")
    g.add_argument("--radius", type=float, default=None, metavar="M",
                   help="prior radius in metres (default: gps_radius_m of the queries, else 30)")
    g.add_argument("--prior-heading", type=float, default=None, metavar="DEG",
                   help="prior heading, degrees clockwise from north")
    g.add_argument("--heading-tol", type=float, default=None, metavar="DEG",
                   help="prior heading tolerance either side (default 30)")
    g.add_argument("--no-prior", action="store_true",
                   help="ignore the queries' gps_* columns: locate over the whole index")


def _prior(args: argparse.Namespace, meta: dict[str, Any]) -> Any:
    return flag_prior(meta, prior_xy=args.prior_xy, prior_latlon=args.prior, radius=args.radius,
                      heading=args.prior_heading, heading_tol=args.heading_tol, no_prior=args.no_prior)


def check_no_index_flags(args: argparse.Namespace) -> None:
    """The prior flags are for an index; on a run folder they are a mistake."""
    used = [f for f, v in (("--prior-xy", args.prior_xy), ("--prior", args.prior), ("--radius", args.radius),
                           ("--prior-heading", args.prior_heading), ("--heading-tol", args.heading_tol),
                           ("--no-prior", args.no_prior or None)) if v is not None]
    if used:
        raise CityGeoError(f"{' '.join(used)}: priors apply to an index (citygeo index), not to a run folder")


def run_locate_index(args: argparse.Namespace) -> int:
    """``citygeo locate INDEX ...`` (see the module doc)."""
    from locate.index.run import localize_index_dataset

    meta = read_index(args.run_dir)
    if args.refine != "local" or args.aoi is not None or args.split is not None or args.height:
        raise CityGeoError("--refine/--aoi/--split/--height apply to a run folder, not to an index")
    prior = _prior(args, meta)
    if args.radius is not None and prior is None and args.no_prior:
        raise CityGeoError("--radius with --no-prior: no prior is used")
    if any(f is not None for f in (args.edges, args.faces, args.depth)):
        if args.queries is not None:
            raise CityGeoError("give either a QUERIES dataset or image files (--edges/--faces), not both")
        print(json.dumps(locate_files_index(args, meta, prior)))  # the answer is data: on stdout
        return 0
    if args.queries is None:
        raise CityGeoError("nothing to localize: give a QUERIES dataset folder, or --edges E.png --faces F.png")
    if args.output is None:
        raise CityGeoError("-o OUT is required with a QUERIES dataset")
    res = localize_index_dataset(args.run_dir, args.queries, args.output, prior=prior, radius=args.radius,
                                 no_prior=args.no_prior, limit=args.limit, progress=show_progress(args))
    m = res["metrics"]
    keys = ("n", "within_1m", "within_5m", "xy_err_median_m", "localized_share", "precision_5m", "ms_per_query")
    out = Path(args.output)
    emit(args, {"predictions": str(out / "predictions.parquet"), "metrics_json": str(out / "metrics.json"),
                "metrics": m},
         json.dumps({k: m.get(k) for k in keys}) + f"\nlocate: wrote {out / 'predictions.parquet'} and metrics.json")
    return 0


def locate_files_index(args: argparse.Namespace, meta: dict[str, Any], prior: Any) -> dict[str, Any]:
    """One query from PNG files over an index: JSON with the answer, its CRS and its confidence."""
    from locate.index.citywide import CityLocalizer
    from locate.photo.png import read_png
    from render.camera import Camera, index_camera

    if args.output is not None:
        raise CityGeoError("-o is for a QUERIES dataset; the single-query form prints JSON")
    if args.edges is None or args.faces is None:
        raise CityGeoError("one query over an index needs --edges E.png and --faces F.png")
    from PIL import Image

    with Image.open(args.edges) if Path(args.edges).is_file() else _missing(args.edges, "edges") as im:
        w, h = im.size
    fov = float(args.fov) if args.fov is not None else index_camera(meta).fov_deg
    loc = CityLocalizer(args.run_dir, camera=Camera(int(w), int(h), fov))
    edges = read_png(args.edges, "edges", (w, h))
    faces = read_png(args.faces, "faces", (w, h))
    a = loc.localize(edges[None], faces[None], [prior])[0]
    pose = a.pose
    if not np.isfinite(pose[0]):
        raise CityGeoError("no index view matched the query (no candidate inside the prior?)")
    lon, lat = to_wgs84(index_crs(meta)).transform(float(pose[0]), float(pose[1]))
    yaw = float(pose[2]) % 360.0
    return {"x": float(pose[0]), "y": float(pose[1]), "crs": meta["crs"], "lat": float(lat), "lon": float(lon),
            "heading_deg": float(heading_from_yaw(yaw)), "yaw_deg": yaw, "pitch_deg": float(pose[3]), "score": a.score,
            "confidence": a.confidence, "localized": a.localized, "tile": a.tile,
            "prior": None if prior is None else prior.as_dict(), "ms": round(1e3 * a.seconds, 1)}


def _missing(path: Path, kind: str) -> Any:
    raise CityGeoError(f"--{kind} {path}: no such file")
