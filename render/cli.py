"""Arguments and entry points of ``citygeo render``, ``citygeo render-merge`` and ``citygeo sheet``.

Import-light: Mitsuba, Dr.Jit and zarr are imported only when a command runs.

* ``citygeo render AOI_DIR -o DATASET_DIR [--variant V] [--size WxH] [--fov DEG] [--depth-far M]
  [--batch N] [--split train|test|all] [--limit N] [--shard K/N] [--resume/--no-resume]``
* ``citygeo render AOI_DIR|TILES_DIR -o DATASET_DIR (--dask local:N | --scheduler ADDRESS) [--shards N]
  [--retries N]``: the same on ``dask.distributed`` workers (see :mod:`render.distributed`); a tiles folder
  (``citygeo tiles``) is rendered tile by tile (in this process without a scheduler) into one dataset;
  several AOI folders into one dataset each, ``DATASET_DIR/<folder name>``.
* ``citygeo render-merge SHARD_DIR... -o DATASET_DIR``: the finished shards of one AOI (``--shard 1/N``
  ... ``N/N``, same settings) into the dataset one unsharded run would have written.
* ``citygeo sheet DATASET_DIR -o sheet.png [--n 16] [--invalid] [--seed S]``
"""

from __future__ import annotations

import argparse
import json
import sys

from citygeo.errors import CityGeoError


def add_render_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("aoi_dir", metavar="AOI_DIR", nargs="+",
                        help="AOI bundle folder (from `citygeo aoi`) or tiles folder (from `citygeo tiles`); "
                             "several AOI folders are rendered in one job into DATASET_DIR/<folder name>")
    parser.add_argument("-o", "--out", required=True, metavar="DATASET_DIR", help="dataset folder to write")
    parser.add_argument("--variant", default=None,
                        help="Mitsuba variant (default: cuda_ad_rgb with a GPU, else llvm_ad_rgb, else scalar_rgb)")
    parser.add_argument("--size", default=None, metavar="WxH",
                        help="image size in pixels (default: the AOI preset's, 160x120 for paper)")
    parser.add_argument("--fov", type=float, default=None, metavar="DEG",
                        help="horizontal field of view in degrees (default: the preset's, 60)")
    parser.add_argument("--depth-far", type=float, default=500.0, metavar="M",
                        help="depth normalization range in metres; sky and beyond = far (default 500)")
    parser.add_argument("--horizon-edge", action=argparse.BooleanOptionalAction, default=True,
                        help="count the horizon (ground/sky boundary) as one of the 8 edges a valid view needs "
                             "(default); --no-horizon-edge leaves it out (the paper's model has no ground)")
    parser.add_argument("--batch", type=int, default=None, metavar="N",
                        help="views per launch (default: one store chunk, 256 views at 160x120)")
    parser.add_argument("--split", choices=("train", "test", "all"), default="all", help="poses to render")
    parser.add_argument("--limit", type=int, default=None, metavar="N",
                        help="render only N poses spread over the selection (quick looks)")
    parser.add_argument("--shard", default=None, metavar="K/N",
                        help="render the K-th of N disjoint parts (join them with `citygeo render-merge`)")
    parser.add_argument("--resume", action=argparse.BooleanOptionalAction, default=True,
                        help="continue an interrupted render in DATASET_DIR (default); --no-resume starts over")
    parser.add_argument("--quiet", action="store_true", help="no progress bar")
    dist = parser.add_argument_group("distributed rendering (dask.distributed)")
    dist.add_argument("--dask", default=None, metavar="local:N",
                      help="render on a LocalCluster of N single-threaded worker processes on this machine")
    dist.add_argument("--scheduler", default=None, metavar="ADDRESS",
                      help="render on the workers of a running Dask scheduler, e.g. tcp://head:8786 (the "
                           "workers must see the same paths)")
    dist.add_argument("--shards", type=int, default=None, metavar="N",
                      help="parts per tile (default: enough to keep every worker busy)")
    dist.add_argument("--retries", type=int, default=3, metavar="N",
                      help="times a part that fails is run again (default 3); a part whose worker dies "
                           "goes to another worker (up to distributed.scheduler.allowed-failures)")


def run_render(args: argparse.Namespace) -> int:
    from render.camera import parse_size
    from render.run import main, parse_shard

    if args.dask or args.scheduler or args.shards is not None or len(args.aoi_dir) > 1 or \
            _is_tiles(args.aoi_dir[0]):
        return _run_distributed(args)
    meta = main(args.aoi_dir[0], args.out, variant=args.variant,
                size=parse_size(args.size) if args.size else None, fov_deg=args.fov,
                depth_far=args.depth_far, batch=args.batch, split=args.split, limit=args.limit,
                shard=parse_shard(args.shard), resume=args.resume, progress=not args.quiet,
                horizon_edge=args.horizon_edge)
    _summary(meta, args.out)
    return 0


def _is_tiles(path: str) -> bool:
    from pathlib import Path

    return (Path(path) / "tiles.json").is_file()


def _run_distributed(args: argparse.Namespace) -> int:
    from render.camera import parse_size
    from render.distributed import main

    if not args.horizon_edge:
        raise CityGeoError("--no-horizon-edge is not supported with --dask, --scheduler or a tiles folder; "
                           "render the AOI in this process")
    if args.shard:
        raise CityGeoError("--shard K/N renders one part by hand; with --dask, --scheduler or a tiles folder "
                           "use --shards N (parts per tile) instead")
    meta = main(args.aoi_dir, args.out, scheduler=args.scheduler, dask=args.dask, shards=args.shards,
                retries=args.retries, progress=not args.quiet, variant=args.variant,
                size=parse_size(args.size) if args.size else None, fov_deg=args.fov, depth_far=args.depth_far,
                batch=args.batch, split=args.split, limit=args.limit, resume=args.resume)
    _summary(meta, args.out)
    d = meta.get("distributed") or {}
    print(json.dumps({k: d.get(k) for k in ("scheduler", "workers", "units", "render_wall_seconds",
                                           "views_per_s_wall")}), file=sys.stderr)
    return 0


def add_merge_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("shards", nargs="+", metavar="SHARD_DIR", help="finished shard datasets")
    parser.add_argument("-o", "--out", required=True, metavar="DATASET_DIR", help="merged dataset folder")
    parser.add_argument("--quiet", action="store_true", help="no progress bar")


def run_merge(args: argparse.Namespace) -> int:
    from render.merge import merge

    meta = merge(args.shards, args.out, progress=not args.quiet)
    _summary(meta, args.out)
    return 0


def add_sheet_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("dataset_dir", metavar="DATASET_DIR", help="dataset folder (from `citygeo render`)")
    parser.add_argument("-o", "--out", required=True, metavar="PNG", help="image file to write")
    parser.add_argument("--n", type=int, default=16, help="number of views (default 16)")
    parser.add_argument("--invalid", action="store_true", help="show invalid views (with their reasons)")
    parser.add_argument("--seed", type=int, default=0, help="which views are drawn (default 0)")


def run_sheet(args: argparse.Namespace) -> int:
    from render.sheet import contact_sheet

    if args.n < 1:
        raise CityGeoError(f"--n {args.n}: must be at least 1")
    path = contact_sheet(args.dataset_dir, args.out, n=args.n, invalid=args.invalid, seed=args.seed)
    print(f"sheet: wrote {path}", file=sys.stderr)
    return 0


def _summary(meta: dict, out: str) -> None:
    keys = ("variant", "views", "valid_views", "invalid", "seconds", "views_per_s", "peak_memory_mb")
    print(json.dumps({"dataset": str(out), **{k: meta.get(k) for k in keys}}))
    if meta.get("valid_share"):
        from render.run import share_line

        split = "train" if "train" in meta["valid_share"] else "all"
        print(f"render: {share_line(meta['valid_share'], split)}", file=sys.stderr)
