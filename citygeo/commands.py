"""Arguments and runners of the city-model commands: ``info``, ``extrude``, ``aoi``, ``tiles``, ``queries``.

``aoi`` and ``tiles`` share their grid options (:func:`add_grid_arguments`, read back by :func:`grid_options`
into a :class:`citygeo.aoi.GridOptions`)."""

from __future__ import annotations

import argparse
import logging
from pathlib import Path

from citygeo import extrude, index_queries, info, queries
from citygeo.aoi import TERRAIN, GridOptions, build_aoi, parse_aoi_size_m, parse_pair
from citygeo.bundle import BUILDINGS, POSES
from citygeo.checks import arg_int, arg_non_negative, arg_positive
from citygeo.cliargs import add_common_arguments, add_output_argument, add_table_format_argument, emit, show_progress
from citygeo.errors import CityGeoError
from citygeo.figures import FORMATS
from citygeo.geoparquet import gpkg_beside
from citygeo.index_meta import is_index_dir
from citygeo.settings import DEFAULT_MARGIN_M, GRID_PRESETS, parse_range
from citygeo.tiles import make_tiles, parse_bbox


def add_info_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("file", type=Path, help="CityGML, CityJSON, OBJ, OSM or footprint file, or a citygeo index folder")
    p.add_argument("--json", action="store_true", help="print what the file holds as one JSON object on stdout "
                   "(without it: a text report on stderr)")
    p.add_argument("--crs", help="the file's CRS where it declares none (e.g. EPSG:28992)")
    add_common_arguments(p)


def run_info(args: argparse.Namespace) -> int:
    from citygeo import index_info

    if index_info.is_index(args.file):  # a localization index (citygeo index): its parts, settings, counts
        report = index_info.index_info_report(args.file, as_json=args.json)
    else:
        report = info.info_report(args.file, as_json=args.json, crs=args.crs)
    if args.json:  # the answer is data: the JSON on stdout (the text form would read the file twice)
        print(report)
    else:
        emit(args, {}, report)
    return 0


def add_extrude_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("sources", nargs="+", type=Path, help="OSM (.osm, .osm.bz2, .osm.pbf) or footprint files "
                   "(.geojson, .gpkg, .parquet)")
    add_output_argument(p, "CityJSON file to write (.city.json)")
    p.add_argument("--crs", help="metric CRS of the output (default: the local UTM zone)")
    p.add_argument("--glb", type=Path, help="also write a GLB mesh for viewers")
    p.add_argument("--level-height", type=float, default=None, help="metres per building level (default 3)")
    add_common_arguments(p)


def run_extrude(args: argparse.Namespace) -> int:
    rules = extrude.HeightRules() if args.level_height is None else extrude.HeightRules(level_height=args.level_height)
    summary = extrude.extrude_files(args.sources, args.output, crs=args.crs, glb=args.glb, rules=rules)
    tight = summary["watertight"]
    emit(args, summary, f"extrude {summary['output']}: {summary['buildings']} buildings "
         f"({summary['building_parts']} parts), {summary['facets']} facets, {summary['triangles']} triangles in "
         f"{summary['crs']}; {tight['yes']} watertight, {tight['no']} not; skipped "
         f"{_counts(summary['skipped'])}, repaired {_counts(summary['repaired'])} ({summary['seconds']:.1f} s)"
         + (f"; GLB {summary['glb']}" if summary.get("glb") else ""))
    return 0


def _counts(counts: dict[str, int]) -> str:
    return ", ".join(f"{k} {v}" for k, v in sorted(counts.items())) or "nothing"


def add_aoi_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("sources", nargs="+", type=Path, help="city model files (any format citygeo reads)")
    add_output_argument(p, "AOI bundle folder to write")
    where = p.add_mutually_exclusive_group(required=True)
    where.add_argument("--center", metavar="LAT,LON", help="AOI centre in WGS84")
    where.add_argument("--center-xy", metavar="X,Y", help="AOI centre in the model CRS")
    p.add_argument("--size", metavar="W[xH]", help="AOI size in metres (default: the preset's)")
    add_grid_arguments(p, "the AOI", "CRS of the sources (where they declare none; overrides a declared one); "
                       "also the metric CRS OSM and footprints are extruded to")
    p.add_argument("--plot", action="store_true", help="write the sampling map (sampling_map.png) into the bundle")
    p.add_argument("--format", action="append", choices=(*FORMATS, "gpkg"), default=None, metavar="FORMAT",
                   help="png, pdf or svg: the sampling map's file format (implies --plot; default png); gpkg: also "
                        "write poses and footprints as GeoPackages beside their GeoParquet files; repeatable "
                        "(--format pdf --format gpkg)")
    add_common_arguments(p)


def add_grid_arguments(p: argparse.ArgumentParser, area: str, crs_help: str) -> None:
    """The options of a :class:`citygeo.aoi.GridOptions` (``citygeo aoi``, ``citygeo tiles``); ``area`` names what
    the margin is around."""
    p.add_argument("--preset", choices=sorted(GRID_PRESETS), default="paper", help="grid preset (default paper)")
    p.add_argument("--step", type=arg_positive, help="grid step in metres")
    p.add_argument("--yaw-step", type=arg_positive, help="yaw step in degrees (must divide 360)")
    p.add_argument("--pitch", metavar="START:STOP:STEP", help="pitch values in degrees, e.g. 0:15:3 or 0,6,12")
    p.add_argument("--margin", type=arg_non_negative, default=DEFAULT_MARGIN_M,
                   help=f"keep buildings this far outside {area} (default {DEFAULT_MARGIN_M:g} m)")
    p.add_argument("--crs", help=crs_help)
    p.add_argument("--terrain", choices=TERRAIN, default="flat",
                   help="flat: every building on one ground plane (default); keep: absolute heights")
    p.add_argument("--camera-height", type=arg_positive, help="camera height above ground (default 1.7 m)")


def grid_options(args: argparse.Namespace) -> GridOptions:
    """The :class:`citygeo.aoi.GridOptions` of arguments parsed with :func:`add_grid_arguments`."""
    return GridOptions(preset=args.preset, step=args.step, yaw_step=args.yaw_step,
                       pitch=parse_range(args.pitch) if args.pitch else None, camera_height=args.camera_height,
                       margin=args.margin, crs=args.crs, terrain=args.terrain)


def run_aoi(args: argparse.Namespace) -> int:
    formats = args.format or []
    figure = [f for f in formats if f in FORMATS]
    if len(set(figure)) > 1:
        raise CityGeoError(f"--format {' and '.join(sorted(set(figure)))}: the sampling map is one file; give one "
                           "of png, pdf, svg (and gpkg, if wanted)")
    meta = build_aoi(
        args.sources, args.output,
        center=parse_pair(args.center, "--center") if args.center else None,
        center_xy=parse_pair(args.center_xy, "--center-xy") if args.center_xy else None,
        size_m=parse_aoi_size_m(args.size) if args.size else None,
        options=grid_options(args), plot=args.plot or bool(figure), plot_format=figure[0] if figure else "png",
    )
    if "gpkg" in formats:
        for name in (POSES, BUILDINGS):
            gpkg_beside(Path(args.output) / name)
    c = meta["counts"]
    tp = max(1, c["train_poses"])
    emit(args, {"aoi": str(args.output), **meta},
         f"AOI bundle {args.output}: {c['buildings']} buildings ({c['buildings_in_aoi']} in the AOI), "
         f"{c['facets']} facets, {c['triangles']} triangles; {c['positions_valid']}/{c['positions']} positions "
         f"outside buildings; {c['train_poses_valid']} train and {c['test_poses_valid']} test poses valid "
         f"({meta['seconds']:.1f} s)\n"
         f"valid share by rule (train poses): inside building {1 - c['train_poses_valid'] / tp:.1%} rejected, "
         f"{c['train_poses_valid'] / tp:.1%} left for the image rules (few edges, little sky) of `citygeo render`")
    return 0


def add_tiles_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("sources", nargs="+", type=Path, help="city model files (any format citygeo reads)")
    add_output_argument(p, "folder for the tiles and tiles.json")
    where = p.add_mutually_exclusive_group(required=True)
    where.add_argument("--bbox", metavar="MINX,MINY,MAXX,MAXY", help="area to tile, in the model CRS")
    where.add_argument("--bbox-wgs84", metavar="W,S,E,N", help="area to tile, in WGS84 degrees (lon,lat,lon,lat)")
    p.add_argument("--tile", type=arg_positive, default=500.0, help="tile size in metres (default 500)")
    add_grid_arguments(p, "each tile", "CRS of the sources where they declare none; also the CRS for OSM extrusion")
    p.add_argument("--max-area", type=arg_positive, default=None, metavar="KM2",
                   help="largest area to tile, in km² (default 25): a larger one is refused before any work")
    p.add_argument("--jobs", type=arg_int(1), default=1, help="tiles built at once, one process each (default 1)")
    p.add_argument("--overwrite", action="store_true", help="replace tiles made with other settings")
    add_table_format_argument(p, "each tile's poses.parquet and buildings.parquet")
    add_common_arguments(p)


def run_tiles(args: argparse.Namespace) -> int:
    from citygeo.areas import check_area, check_degrees_bbox, wgs84_area_km2

    bbox = parse_bbox(args.bbox) if args.bbox else None
    bbox_wgs84 = parse_bbox(args.bbox_wgs84, "--bbox-wgs84") if args.bbox_wgs84 else None
    if bbox_wgs84 is not None:  # before any work
        check_degrees_bbox(bbox_wgs84)
        check_area(wgs84_area_km2(bbox_wgs84), args.max_area, f"--bbox-wgs84 {args.bbox_wgs84}")
    else:
        assert bbox is not None
        check_area((bbox[2] - bbox[0]) * (bbox[3] - bbox[1]) / 1e6, args.max_area, f"--bbox {args.bbox}")
    index = make_tiles(
        args.sources, args.output,
        bbox=bbox,
        bbox_wgs84=bbox_wgs84,
        tile=args.tile, options=grid_options(args), jobs=args.jobs, overwrite=args.overwrite,
        progress=show_progress(args),
    )
    if args.format == "gpkg":
        for t in index["tiles"]:
            for name in (POSES, BUILDINGS):
                gpkg_beside(Path(args.output) / t["path"] / name)
    c = index["counts"]
    emit(args, {"tiles_dir": str(args.output), **index},
         f"tiles {args.output}: {len(index['tiles'])} of {index['nx']}x{index['ny']} tiles of {index['tile']:g} m "
         f"built ({index['tiles_margin_only']} with margin buildings only, {index['tiles_empty']} empty); "
         f"{c['train_poses_valid']} train and {c['test_poses_valid']} test poses valid; "
         f"{index['seconds']:.1f} s, peak memory {index['peak_rss_mb']:.0f} MB")
    if not index["grid_joins"]:
        logging.getLogger("citygeo").warning(
            "note: the step %g m does not divide the tile %g m, so the tiles' pose grids do not join into one grid",
            index["grid"]["step"], index["tile"])
    return 0


def add_queries_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("aoi_dir", metavar="AOI", type=Path,
                   help="AOI bundle folder (from `citygeo aoi`) or localization index (from `citygeo index`)")
    add_output_argument(p, "pose table to write", metavar="POSES.parquet")
    p.add_argument("--n", type=int, required=True, help="number of poses")
    p.add_argument("--seed", type=arg_int(0), default=0, help="random seed (default 0)")
    p.add_argument("--z-jitter", type=arg_non_negative, default=0.0, metavar="M",
                   help="jitter the camera height by up to ±M metres (default 0)")
    p.add_argument("--recipe", choices=tuple(queries.CAMERA_RECIPES), default=None,
                   help="per-pose camera draws: photo-like (roll ±5°, field of view 50-75°, height ±0.5 m)")
    p.add_argument("--gps-error", type=arg_positive, default=None, metavar="M",
                   help="add a simulated GPS fix per pose (gps_x, gps_y uniform in a disc of M metres around it, "
                        "gps_radius_m = M): the prior `citygeo locate INDEX` reads")
    add_table_format_argument(p, "POSES.parquet")
    add_common_arguments(p)


def run_queries(args: argparse.Namespace) -> int:
    run = index_queries.write_index_query_poses if is_index_dir(args.aoi_dir) else queries.write_query_poses
    summary = run(args.aoi_dir, args.output, args.n, args.seed, args.z_jitter, recipe=args.recipe,
                  gps_error=args.gps_error)
    if args.format == "gpkg":
        summary["gpkg"] = str(gpkg_beside(args.output))
    emit(args, summary, f"queries: wrote {summary['n']} poses to {summary['poses']} (seed {summary['seed']})"
         + (f" and {summary['gpkg']}" if summary.get("gpkg") else ""))
    return 0
