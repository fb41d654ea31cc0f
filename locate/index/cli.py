"""``citygeo index`` and the prior flags of ``citygeo locate`` (every map's: :mod:`locate.cli`).

* ``citygeo index SOURCE... -o INDEX [--bbox X0,Y0,X1,Y1 | --bbox-wgs84 W,S,E,N] [--crs] [--tile M] [--step M]
  [--yaw-step D] [--pitch A:B:S] [--size WxH] [--fov DEG] [--dask local:N | --scheduler ADDR] [--preset NAME]
  [-q]``: :func:`locate.index.build_index`;
* :func:`add_prior_arguments`: ``--prior-xy X,Y | --prior LAT,LON``, ``--radius M``, ``--prior-heading DEG
  --heading-tol DEG``, ``--no-prior``.
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

from citygeo.checks import arg_int, arg_positive, arg_range
from citygeo.cliargs import add_common_arguments, add_output_argument, emit, show_progress
from citygeo.settings import parse_range
from citygeo.tiles import parse_bbox
from locate.index.build import build_index
from locate.index.settings import INDEX_PRESETS, index_preset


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
    p.add_argument("--photo-steps", type=arg_int(0), default=None, metavar="N",
                   help="training steps of the photo (silhouette) descriptor; 0: none (default: as --steps)")
    p.add_argument("--calibration", type=arg_int(8), default=None, metavar="N",
                   help="held-out queries that calibrate the confidence (preset)")
    p.add_argument("--max-area", type=arg_positive, default=None, metavar="KM2",
                   help="largest area to index, in km² (default 25): a larger one is refused before any work")
    p.add_argument("--keep-views", action="store_true", help="keep the rendered grid views (views/) in the index; "
                   "by default they are dropped once described (the tiles render any view again)")
    p.add_argument("--descriptor", type=Path, default=None, metavar="MODEL",
                   help="use this trained descriptor (another index's descriptor/model.pt) instead of training one")
    p.add_argument("--photo-descriptor", type=Path, default=None, metavar="MODEL",
                   help="use this trained photo descriptor (another index's photo/model.pt) instead of training one")
    dist = p.add_mutually_exclusive_group()
    dist.add_argument("--dask", default=None, metavar="local:N", help="render the views on N local Dask workers")
    dist.add_argument("--scheduler", default=None, metavar="ADDR", help="render on a running Dask scheduler's workers")
    add_common_arguments(p)


def run_index(args: argparse.Namespace) -> int:
    from render.camera import parse_image_size_px

    s = index_preset(args.preset, tile=args.tile, margin=args.margin, step=args.step, yaw_step=args.yaw_step,
                     pitch=parse_range(args.pitch) if args.pitch else None,
                     size=parse_image_size_px(args.size) if args.size else None, fov_deg=args.fov, steps=args.steps,
                     photo_steps=args.photo_steps, calibration_queries=args.calibration)
    meta = build_index(args.sources, args.output, bbox=parse_bbox(args.bbox) if args.bbox else None,
                       bbox_wgs84=parse_bbox(args.bbox_wgs84, "--bbox-wgs84") if args.bbox_wgs84 else None,
                       crs=args.crs, preset=args.preset, settings=s, dask=args.dask, scheduler=args.scheduler,
                       progress=show_progress(args), keep_views=args.keep_views, descriptor=args.descriptor,
                       photo_descriptor=args.photo_descriptor, max_area_km2=args.max_area)
    c, conf = meta["counts"], meta.get("confidence") or {}
    summary = {"index": str(args.output), "tiles": c["tiles"], "views": c["valid_views"],
               "descriptors": c["descriptors"], "build_seconds": meta["build_seconds"],
               "peak_memory_mb": meta["peak_memory_mb"], "threshold": conf.get("threshold"),
               "calibration_precision_5m": conf.get("precision_5m"), "size_bytes": meta.get("size_bytes"),
               "update": meta.get("update")}
    emit(args, summary, f"index {args.output}: {c['tiles']} tiles, {c['valid_views']} valid views, "
         f"{c['descriptors']} descriptors in {meta['build_seconds']:.0f} s (peak memory "
         f"{meta['peak_memory_mb']:.0f} MB); confidence threshold {conf.get('threshold')}, calibration precision "
         f"within 5 m {conf.get('precision_5m')}" + _update_note(meta.get("update")))
    return 0


def _update_note(update: dict[str, Any] | None) -> str:
    """The text of an index that followed its changed city model (``index.json`` ``update``)."""
    if not update:
        return ""
    return (f"; followed the changed model: rebuilt {update['tiles_rebuilt']} of {update['tiles']} tiles "
            f"({update['rows_removed']} database rows replaced by {update['rows_added']})")


def add_prior_arguments(p: argparse.ArgumentParser) -> None:
    """The prior flags of ``citygeo locate INDEX`` (see :mod:`locate.priors`)."""
    g = p.add_argument_group("a GPS prior (any map; a photo's EXIF fix is used unless --no-prior)")
    g.add_argument("--prior-xy", default=None, metavar="X,Y", help="prior position in the index's CRS")
    g.add_argument("--prior", default=None, metavar="LAT,LON", help="prior position in WGS84")
    g.add_argument("--radius", type=float, default=None, metavar="M",
                   help="prior radius in metres (default: gps_radius_m of the queries, else 30)")
    g.add_argument("--prior-heading", type=float, default=None, metavar="DEG",
                   help="prior heading, degrees clockwise from north")
    g.add_argument("--heading-tol", type=float, default=None, metavar="DEG",
                   help="prior heading tolerance either side (default 30)")
    g.add_argument("--no-prior", action="store_true",
                   help="ignore the queries' gps_* columns and a photo's EXIF GPS: locate over the whole map")
