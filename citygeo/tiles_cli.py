"""Arguments and entry point of ``citygeo tiles`` (import-light: the stage is imported when it runs)."""

from __future__ import annotations

import argparse
from pathlib import Path

from citygeo.checks import arg_int, arg_non_negative, arg_positive
from citygeo.settings import DEFAULT_MARGIN_M, PRESETS


def add_tiles_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("sources", nargs="+", type=Path, help="city model files (any format citygeo reads)")
    p.add_argument("-o", "--output", type=Path, required=True, help="folder for the tiles and tiles.json")
    where = p.add_mutually_exclusive_group(required=True)
    where.add_argument("--bbox", metavar="MINX,MINY,MAXX,MAXY", help="area to tile, in the model CRS")
    where.add_argument("--bbox-wgs84", metavar="W,S,E,N", help="area to tile, in WGS84 degrees (lon,lat,lon,lat)")
    p.add_argument("--tile", type=arg_positive, default=500.0, help="tile size in metres (default 500)")
    p.add_argument("--preset", choices=sorted(PRESETS), default="paper", help="grid preset (default paper)")
    p.add_argument("--step", type=arg_positive, help="grid step in metres")
    p.add_argument("--yaw-step", type=arg_positive, help="yaw step in degrees (must divide 360)")
    p.add_argument("--pitch", metavar="START:STOP:STEP", help="pitch values in degrees, e.g. 0:15:3 or 0,6,12")
    p.add_argument("--margin", type=arg_non_negative, default=DEFAULT_MARGIN_M,
                   help=f"keep buildings this far outside each tile (default {DEFAULT_MARGIN_M:g} m)")
    p.add_argument("--crs", help="CRS of the sources where they declare none; also the CRS for OSM extrusion")
    p.add_argument("--terrain", choices=("flat", "keep"), default="flat",
                   help="flat: every building on one ground plane (default); keep: absolute heights")
    p.add_argument("--camera-height", type=arg_positive, help="camera height above ground (default 1.7 m)")
    p.add_argument("--jobs", type=arg_int(1), default=1, help="tiles built at once, one process each (default 1)")
    p.add_argument("--overwrite", action="store_true", help="replace tiles made with other settings")
    p.add_argument("--no-progress", dest="progress", action="store_false", help="no progress bar")


def run_tiles(args: argparse.Namespace) -> int:
    from citygeo.settings import parse_range
    from citygeo.tiles import make_tiles, parse_bbox

    index = make_tiles(
        args.sources, args.output,
        bbox=parse_bbox(args.bbox) if args.bbox else None,
        bbox_wgs84=parse_bbox(args.bbox_wgs84, "--bbox-wgs84") if args.bbox_wgs84 else None,
        tile=args.tile, preset=args.preset, step=args.step, yaw_step=args.yaw_step,
        pitch=parse_range(args.pitch) if args.pitch else None, margin=args.margin, crs=args.crs,
        terrain=args.terrain, camera_height=args.camera_height, jobs=args.jobs, overwrite=args.overwrite,
        progress=args.progress,
    )
    c = index["counts"]
    print(f"tiles {args.output}: {len(index['tiles'])} of {index['nx']}x{index['ny']} tiles of {index['tile']:g} m "
          f"built ({index['tiles_margin_only']} with margin buildings only, {index['tiles_empty']} empty); "
          f"{c['train_poses_valid']} train and {c['test_poses_valid']} test poses valid; "
          f"{index['seconds']:.1f} s, peak memory {index['peak_rss_mb']:.0f} MB")
    if not index["grid_joins"]:
        print(f"note: the step {index['grid']['step']:g} m does not divide the tile {index['tile']:g} m, so the "
              "tiles' pose grids do not join into one grid")
    return 0
