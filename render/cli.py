"""Arguments and entry points of ``citygeo render``, ``citygeo render-merge`` and ``citygeo sheet``.

Mitsuba, Dr.Jit and zarr are imported only when a command runs (by the stage modules).

* ``citygeo render AOI_DIR -o DATASET_DIR [--variant V] [--size WxH] [--fov DEG] [--depth-far M]
  [--batch N] [--split train|test|all] [--limit N] [--shard K/N] [--resume/--no-resume]``
* ``citygeo render AOI_DIR --poses POSES.parquet -o DATASET_DIR [--size WxH] [--fov DEG]``: the views of a
  pose table (``citygeo queries``) instead of the grid; the dataset's poses.parquet keeps its columns.
* ``citygeo render AOI_DIR|TILES_DIR -o DATASET_DIR (--dask local:N | --scheduler ADDRESS) [--shards N]
  [--retries N]``: the same on ``dask.distributed`` workers (see :mod:`render.distributed`); a tiles folder
  (``citygeo tiles``) is rendered tile by tile (in this process without a scheduler) into one dataset;
  several AOI folders into one dataset each, ``DATASET_DIR/<folder name>``.
* ``citygeo render INDEX --poses POSES.parquet -o DATASET_DIR``: a pose table over a localization index
  (``citygeo index``), each view in its tile's scene (:mod:`render.index_render`).
* ``citygeo render-merge SHARD_DIR... -o DATASET_DIR``: the finished shards of one AOI (``--shard 1/N``
  ... ``N/N``, same settings) into the dataset one unsharded run would have written.
* ``citygeo sheet DATASET_DIR -o sheet.png [--n 16] [--invalid] [--seed S]``
"""

from __future__ import annotations

import argparse
from pathlib import Path

from citygeo.checks import arg_int, arg_positive, arg_range
from citygeo.cliargs import add_common_arguments, add_output_argument, add_table_format_argument, emit, show_progress
from citygeo.errors import CityGeoError
from citygeo.figures import add_format_argument, figure_path
from citygeo.geoparquet import gpkg_beside
from citygeo.index_meta import is_index_dir
from citygeo.io import check_output_file, read_json
from render import corrupt
from render.camera import parse_image_size_px
from render.distributed import render_distributed
from render.merge import merge_shards
from render.run import parse_shard, render_aoi, share_line
from render.sheet import SHEET_FILE, contact_sheet
from render.store import POSES


def add_render_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("aoi_dir", metavar="AOI_DIR", nargs="+", type=Path,
                        help="AOI bundle folder (from `citygeo aoi`), tiles folder (from `citygeo tiles`) or, with "
                             "--poses, a localization index (from `citygeo index`); several AOI folders are "
                             "rendered in one job into DATASET_DIR/<folder name>")
    add_output_argument(parser, "dataset folder to write", aliases=("--out",), metavar="DATASET_DIR")
    parser.add_argument("--variant", default=None,
                        help="Mitsuba variant (default: cuda_ad_rgb with a GPU, else llvm_ad_rgb, else scalar_rgb)")
    parser.add_argument("--size", default=None, metavar="WxH",
                        help="image size in pixels (default: the AOI preset's, 160x120 for paper)")
    parser.add_argument("--fov", type=arg_range(0, 180, lo_open=True, hi_open=True), default=None, metavar="DEG",
                        help="horizontal field of view in degrees (default: the preset's, 60)")
    parser.add_argument("--depth-far", type=arg_positive, default=500.0, metavar="M",
                        help="depth normalization range in metres; sky and beyond = far (default 500)")
    parser.add_argument("--horizon-edge", action=argparse.BooleanOptionalAction, default=True,
                        help="count the horizon (ground/sky boundary) as one of the 8 edges a valid view needs "
                             "(default); --no-horizon-edge leaves it out (the paper's model has no ground)")
    parser.add_argument("--batch", type=arg_int(1), default=None, metavar="N",
                        help="views per launch (default: one store chunk, 256 views at 160x120)")
    parser.add_argument("--split", choices=("train", "test", "all"), default="all",
                        help="poses to render: the training grid, the mid-points or both")
    parser.add_argument("--limit", type=arg_int(1), default=None, metavar="N",
                        help="render only N poses spread over the selection (quick looks)")
    parser.add_argument("--shard", default=None, metavar="K/N",
                        help="render the K-th of N disjoint parts (join them with `citygeo render-merge`)")
    parser.add_argument("--resume", action=argparse.BooleanOptionalAction, default=True,
                        help="continue an interrupted render in DATASET_DIR (default); --no-resume starts over")
    parser.add_argument("--poses", type=Path, default=None, metavar="POSES.parquet",
                        help="render this pose table (from `citygeo queries`: x, y, yaw_deg, pitch_deg, optional z "
                             "above ground) instead of the AOI's grid")
    parser.add_argument("--skip-invalid", action="store_true",
                        help="with --poses: drop (and count) the rows outside the documented ranges (x, y outside "
                             "the AOI, pitch not in (-90, 90), yaw beyond ±360, z not in (0, 1000] m) instead of "
                             "refusing the table")
    add_table_format_argument(parser, "the dataset's poses.parquet")
    add_common_arguments(parser)
    dist = parser.add_argument_group("distributed rendering (dask.distributed)")
    dist.add_argument("--dask", default=None, metavar="local:N",
                      help="render on a LocalCluster of N single-threaded worker processes on this machine")
    dist.add_argument("--scheduler", default=None, metavar="ADDRESS",
                      help="render on the workers of a running Dask scheduler, e.g. tcp://head:8786 (the "
                           "workers must see the same paths)")
    dist.add_argument("--shards", type=int, default=None, metavar="N",
                      help="parts per tile (default: enough to keep every worker busy)")
    dist.add_argument("--retries", type=arg_int(0), default=3, metavar="N",
                      help="times a part that fails is run again (default 3); a part whose worker dies "
                           "goes to another worker (up to distributed.scheduler.allowed-failures)")


def _gpkg_poses(args: argparse.Namespace) -> None:
    """``--format gpkg``: the written dataset's ``poses.parquet`` (each dataset's, for a list) also as GeoPackage."""
    if getattr(args, "format", "parquet") != "gpkg":
        return
    out = Path(args.output)
    index = out / "datasets.json"
    folders = [out / d["path"] for d in read_json(index)["datasets"].values()] if index.is_file() else [out]
    for folder in folders:
        gpkg_beside(folder / POSES)


def run_render(args: argparse.Namespace) -> int:
    poses = getattr(args, "poses", None)
    if args.skip_invalid and not poses:
        raise CityGeoError("--skip-invalid applies to a --poses table")
    if is_index_dir(args.aoi_dir[0]):
        return _run_index(args)
    if args.dask or args.scheduler or args.shards is not None or len(args.aoi_dir) > 1 or \
            _is_tiles(args.aoi_dir[0]):
        if poses:
            raise CityGeoError("--poses renders one AOI in this process; drop --dask/--scheduler/--shards")
        return _run_distributed(args)
    meta = render_aoi(args.aoi_dir[0], args.output, variant=args.variant,
                      image_size_px=parse_image_size_px(args.size) if args.size else None, fov_deg=args.fov,
                      depth_far=args.depth_far, batch=args.batch, split=args.split, limit=args.limit,
                      shard=parse_shard(args.shard), resume=args.resume, progress=show_progress(args), poses=poses,
                      horizon_edge=args.horizon_edge, skip_invalid=args.skip_invalid)
    _gpkg_poses(args)
    _summary(args, meta, args.output)
    return 0


def _run_index(args: argparse.Namespace) -> int:
    """``citygeo render INDEX --poses P -o Q``: a pose table over a localization index (:mod:`render.index_render`)."""
    from render.index_render import render_index_poses

    if args.poses is None:
        raise CityGeoError(f"{args.aoi_dir[0]} is a localization index: its own views are rendered by `citygeo "
                           "index`; give --poses POSES.parquet (e.g. from `citygeo queries INDEX`) to render queries")
    if len(args.aoi_dir) > 1 or args.dask or args.scheduler or args.shards is not None or args.shard:
        raise CityGeoError("--poses over an index renders one pose table in this process; drop the other folders "
                           "and --dask/--scheduler/--shards/--shard")
    if args.split != "all" or args.limit is not None:
        raise CityGeoError("--split and --limit apply to a bundle's grid, not to a --poses table")
    meta = render_index_poses(args.aoi_dir[0], args.poses, args.output,
                              image_size_px=parse_image_size_px(args.size) if args.size else None, fov_deg=args.fov,
                              variant=args.variant, depth_far=args.depth_far, batch=args.batch, resume=args.resume,
                              progress=show_progress(args), horizon_edge=args.horizon_edge,
                              skip_invalid=args.skip_invalid)
    _gpkg_poses(args)
    _summary(args, meta, args.output)
    return 0


def _is_tiles(path: Path) -> bool:
    return (Path(path) / "tiles.json").is_file()


def _run_distributed(args: argparse.Namespace) -> int:
    if not args.horizon_edge:
        raise CityGeoError("--no-horizon-edge is not supported with --dask, --scheduler or a tiles folder; "
                           "render the AOI in this process")
    if args.shard:
        raise CityGeoError("--shard K/N renders one part by hand; with --dask, --scheduler or a tiles folder "
                           "use --shards N (parts per tile) instead")
    meta = render_distributed(args.aoi_dir, args.output, scheduler=args.scheduler, dask=args.dask, shards=args.shards,
                retries=args.retries, progress=show_progress(args), variant=args.variant,
                image_size_px=parse_image_size_px(args.size) if args.size else None, fov_deg=args.fov,
                depth_far=args.depth_far,
                batch=args.batch, split=args.split, limit=args.limit, resume=args.resume)
    d = meta.get("distributed") or {}
    _gpkg_poses(args)
    _summary(args, meta, args.output, {"distributed": {k: d.get(k) for k in (
        "scheduler", "workers", "units", "render_wall_seconds", "views_per_s_wall")}})
    return 0


def add_merge_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("shards", nargs="+", metavar="SHARD_DIR", type=Path, help="finished shard datasets")
    add_output_argument(parser, "merged dataset folder", aliases=("--out",), metavar="DATASET_DIR")
    add_table_format_argument(parser, "the merged poses.parquet")
    add_common_arguments(parser)


def run_merge(args: argparse.Namespace) -> int:
    meta = merge_shards(args.shards, args.output, progress=show_progress(args))
    _gpkg_poses(args)
    _summary(args, meta, args.output)
    return 0


def add_sheet_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("dataset_dir", metavar="DATASET_DIR", type=Path, help="dataset folder (from `citygeo render`)")
    add_output_argument(parser, "image file to write (.png, .pdf or .svg)", aliases=("--out",), metavar="FILE")
    add_format_argument(parser, "the sheet")
    parser.add_argument("--n", type=arg_int(1), default=16, help="number of views (default 16)")
    parser.add_argument("--invalid", action="store_true", help="show invalid views (with their reasons)")
    parser.add_argument("--seed", type=arg_int(0), default=0, help="which views are drawn (default 0)")
    add_common_arguments(parser)


def run_sheet(args: argparse.Namespace) -> int:
    if args.n < 1:
        raise CityGeoError(f"--n {args.n}: must be at least 1")
    out = check_output_file(figure_path(args.output, args.format), SHEET_FILE, [args.dataset_dir])
    path = contact_sheet(args.dataset_dir, out, n=args.n, invalid=args.invalid, seed=args.seed)
    emit(args, {"sheet": str(path), "n": args.n, "invalid": bool(args.invalid)}, f"sheet: wrote {path}")
    return 0


def _summary(args: argparse.Namespace, meta: dict, out: Path, extra: dict | None = None) -> None:
    """A dataset's summary: a text line on stderr, with ``--json`` the JSON object on stdout."""
    keys = ("variant", "views", "valid_views", "invalid", "valid_share", "seconds", "views_per_s",
            "peak_memory_mb")
    result = {"dataset": str(out), **{k: meta.get(k) for k in keys}, **(extra or {})}

    name = getattr(args, "command", None) or "render"

    def text() -> str:
        rate = f", {meta['views_per_s']:.0f} views/s" if meta.get("views_per_s") else ""
        line = (f"{name}: {out}: {meta.get('views')} views, {meta.get('valid_views')} valid"
                f" ({meta.get('variant')}, {float(meta.get('seconds') or 0):.1f} s{rate})")
        if meta.get("valid_share"):
            split = "train" if "train" in meta["valid_share"] else "all"
            line += f"\n{name}: {share_line(meta['valid_share'], split)}"
        if result.get("distributed"):
            d = result["distributed"]
            line += (f"\n{name}: {d.get('units')} parts on {d.get('workers')} workers, "
                     f"{d.get('views_per_s_wall')} views/s wall")
        return line
    emit(args, result, text)


def add_corrupt_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("dataset", metavar="DATASET", type=Path, help="dataset folder (from `citygeo render`)")
    add_output_argument(p, "corrupted dataset folder to write", metavar="DATASET2")
    p.add_argument("--recipe", choices=tuple(corrupt.RECIPES), default=None,
                   help="named settings (photo-like: distortion, trees, windows, missing vertical edges, an "
                        "occluder, edge noise); the flags below override it")
    p.add_argument("--edge-drop", type=arg_range(0, 1), default=None, metavar="P",
                   help="drop each edge pixel with probability P")
    p.add_argument("--edge-add", type=arg_range(0, 1), default=None, metavar="P",
                   help="turn each non-edge pixel into an edge pixel with probability P")
    p.add_argument("--occluders", type=arg_int(0), default=None, metavar="K",
                   help="occluder rectangles per view (lower half)")
    p.add_argument("--distortion", type=arg_range(0, corrupt.MAX_DISTORTION), default=None, metavar="K",
                   help="radial distortion: k1 uniform in [-K, K] per view (kept in poses.parquet)")
    p.add_argument("--trees", type=arg_int(0), default=None, metavar="T",
                   help="trees per view, in front of everything, marked unknown")
    p.add_argument("--windows", type=arg_range(0, 1), default=None, metavar="P",
                   help="window-grid clutter inside the facades of a view, with probability P")
    p.add_argument("--vertical-drop", type=arg_range(0, 1), default=None, metavar="P",
                   help="remove each vertical edge run (facade corners) with probability P")
    p.add_argument("--label-set", default=None, metavar="SET",
                   help="also write a label map in this label set (cityscapes, cityscapes-train, ade20k, mapillary "
                        "or MAP.toml)")
    p.add_argument("--label-pngs", type=arg_int(0), default=0, metavar="N",
                   help="with --label-set: also save the first N valid views' label maps as DATASET2/labels/<i>.png")
    p.add_argument("--seed", type=arg_int(0), default=0, help="random seed (default 0)")
    add_table_format_argument(p, "the dataset's poses.parquet")
    add_common_arguments(p)


def run_corrupt(args: argparse.Namespace) -> int:
    spec = corrupt.Corruption.recipe(args.recipe, edge_drop=args.edge_drop, edge_add=args.edge_add,
                                     occluders=args.occluders, distortion=args.distortion, trees=args.trees,
                                     windows=args.windows, vertical_drop=args.vertical_drop)
    meta = corrupt.corrupt_dataset(args.dataset, args.output, spec, args.seed, progress=show_progress(args),
                                   label_set_name=args.label_set, label_pngs=args.label_pngs)
    _gpkg_poses(args)
    labels = meta.get("labels", {}).get("label_set")
    emit(args, {"dataset": str(args.output), "views": meta.get("views"), "corruption": meta["corruption"],
                "labels": labels},
         f"corrupt: wrote {args.output} ({meta.get('views')} views; {meta['corruption']}"
         + (f"; label maps in {labels}" if labels else "") + ")")
    return 0
