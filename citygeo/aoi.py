"""``citygeo aoi``: carve an area of interest out of city models and lay its pose grid.

Steps: load the sources into one CRS; place the AOI from a WGS84 or model-CRS centre; keep every building
whose footprint reaches within ``margin`` metres of the AOI (they are seen from inside it); bring the
terrain to a common ground; add a ground plane; lay the training grid and the mid-point test grid; mark
camera positions inside buildings invalid; write the bundle (:mod:`citygeo.bundle`) atomically.

**Terrain.** ``terrain="flat"`` (default) moves every building down by its own ground height (the lowest
z of its geometry), so all buildings stand on one plane z = 0 and cameras sit ``camera_height`` above it.
Absolute heights are lost (a building on a hill and one in a valley stand on the same plane), relative
heights within each building are kept; on sloping streets the downhill side of a building may float up
to the slope's drop. ``terrain="keep"`` keeps absolute heights instead: a ground surface is interpolated
from the buildings' ground heights (linear between footprints, nearest outside), and each camera sits
``camera_height`` above that surface at its position.
"""

from __future__ import annotations

import time
from collections import Counter
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import shapely
from pyproj import CRS

from citygeo.bundle import AOI_JSON, AOI_KIND, BUILDINGS, MESH_NPZ, MESH_PLY, POSES, Mesh
from citygeo.checks import check_pair, check_size, non_negative, renamed_argument
from citygeo.city import City, SurfaceClass, skipped_note
from citygeo.crs import (
    CRS_HINT,
    check_extent,
    check_metric,
    crs_label,
    from_wgs84,
    parse_crs,
    swapped_note,
    to_wgs84,
    wgs84_point_in,
)
from citygeo.errors import CityGeoError, CRSError
from citygeo.figures import check_format
from citygeo.geoparquet import with_heading, write_geoparquet
from citygeo.grid import pose_grid
from citygeo.io import check_output_dir, output_dir, sha256, write_json
from citygeo.load import load_city
from citygeo.plots import sampling_map
from citygeo.settings import DEFAULT_MARGIN_M, GridSpec, grid_preset
from citygeo.sources import is_footprint_source

OWN_FILES = frozenset(AOI_KIND.holds)
"""What a bundle folder holds of its own; a rebuild refuses a bundle holding anything else."""
GROUND_EXTENT_M = 5000.0
"""The ground plane reaches this far beyond the AOI and margin, so level rays meet it below the horizon."""


def load_sources(sources: list[Path], crs: str | CRS | None = None) -> City:
    """Load and merge source files into one city in one CRS (footprint sources extruded into it)."""
    if not sources:
        raise CityGeoError("no source files given")
    target = parse_crs(crs) if crs is not None else None
    models = [p for p in sources if not is_footprint_source(p)]
    footprints = [p for p in sources if is_footprint_source(p)]
    cities = [load_city(p, crs=target) for p in models]
    for c in cities:
        if target is None and c.crs is not None:
            target = c.crs
    cities += [load_city(p, crs=target) for p in footprints]
    for p, c in zip(models + footprints, cities, strict=True):
        for b in c.buildings:
            b.attributes.setdefault("source_file", p.name)
        if c.crs is None:
            raise CRSError(f"{p}: the file declares no coordinate reference system; {CRS_HINT}")
        check_metric(c.crs, str(p))
        check_extent(c.crs, c.extent(), str(p))
        if target is not None and not c.crs.equals(target):
            raise CRSError(f"{p}: its CRS {crs_label(c.crs)} differs from {crs_label(target)}; load sources "
                           "of one CRS together, or pass --crs to read them all as one")
    return City.merge(cities)


def parse_aoi_size_m(text: str) -> tuple[float, float]:
    """``W`` or ``WxH`` in metres."""
    try:
        parts = [float(p) for p in text.lower().split("x")]
        if len(parts) == 1:
            parts = parts * 2
        if len(parts) != 2:
            raise ValueError
    except ValueError:
        raise CityGeoError(f"bad size {text!r}: use W or WxH in metres, e.g. 400 or 400x300") from None
    return check_size(parts, f"bad size {text!r}")


def parse_pair(text: str, what: str) -> tuple[float, float]:
    try:
        a, b = (float(p) for p in text.split(","))
    except ValueError:
        raise CityGeoError(f"bad {what} {text!r}: use two numbers separated by a comma") from None
    return check_pair((a, b), f"bad {what} {text!r}")


def check_output(out: str | Path, inputs: list[str | Path] | tuple[str | Path, ...] = ()) -> Path:
    """Refuse an output path that is not new, empty or an AOI bundle holding only its own files (the
    output rule, :func:`citygeo.io.check_output_dir`: a bundle replaces the whole folder)."""
    return check_output_dir(out, AOI_KIND, inputs)


TERRAIN = ("flat", "keep")


@dataclass(frozen=True)
class GridOptions:
    """How AOI bundles are made, as :func:`build_aoi` and :func:`citygeo.tiles.make_tiles` (``citygeo aoi``,
    ``citygeo tiles``: :func:`citygeo.commands.add_grid_arguments`) take it: a grid preset, what overrides
    its pose grid (None: the preset's), the sources' CRS, the crop margin and the terrain mode."""

    preset: str = "paper"
    step: float | None = None  # grid step (m)
    yaw_step: float | None = None  # degrees; must divide 360
    pitch: tuple[float, ...] | None = None  # degrees
    camera_height: float | None = None  # m above ground
    margin: float = DEFAULT_MARGIN_M  # buildings this far outside the AOI are kept (m)
    crs: str | CRS | None = None  # the sources' CRS where they declare none (and OSM's extrusion CRS)
    terrain: str = "flat"  # flat: one ground plane; keep: absolute heights

    def checked(self) -> GridOptions:
        """These options with a known preset and terrain and a margin of 0 or more (a clear error if not)."""
        grid_preset(self.preset)
        if self.terrain not in TERRAIN:
            raise CityGeoError(f"unknown terrain mode {self.terrain!r}: use flat or keep")
        non_negative(self.margin, "margin")
        return self

    def grid(self) -> GridSpec:
        """The preset's pose grid with the overrides."""
        pre = grid_preset(self.preset).grid
        try:
            return GridSpec(step=pre.step if self.step is None else self.step,
                            yaw_step=pre.yaw_step if self.yaw_step is None else self.yaw_step,
                            pitch=tuple(self.pitch) if self.pitch else pre.pitch,
                            camera_height=pre.camera_height if self.camera_height is None else self.camera_height)
        except ValueError as exc:
            raise CityGeoError(f"bad grid: {exc}") from None


def build_aoi(
    sources: list[str | Path],
    out: str | Path,
    *,
    center: tuple[float, float] | None = None,
    center_xy: tuple[float, float] | None = None,
    size_m: tuple[float, float] | None = None,
    options: GridOptions | None = None,
    plot: bool = False,
    plot_format: str = "png",
    size: tuple[float, float] | None = None,
) -> dict[str, Any]:
    """Build an AOI bundle: the city cropped to an area, its mesh with facet ids, footprints and the pose grid.

    Parameters
    ----------
    sources : list of str or Path
        City model files (any format :func:`citygeo.load_city` reads), of one CRS.
    out : str or Path
        The bundle folder to write (built aside and moved into place; an existing folder that is not a bundle
        is refused).
    center : (float, float), optional
        The AOI centre as (latitude, longitude) in WGS84; give it or ``center_xy``.
    center_xy : (float, float), optional
        The AOI centre as (x, y) in the model CRS.
    size_m : (float, float), optional
        The AOI's width and height in metres (default: the grid preset's).
    options : GridOptions, optional
        The grid preset and its overrides (step, yaw step, pitch, camera height), the CRS, margin and terrain.
    plot : bool
        Also draw the sampling map (``sampling_map.<plot_format>``) into the bundle.
    plot_format : {"png", "pdf", "svg"}
        The sampling map's file format.
    size : (float, float), optional
        Deprecated name of ``size_m`` (a :class:`DeprecationWarning`).

    Returns
    -------
    dict
        The bundle's ``aoi.json``: ``origin``, ``size``, ``center``, ``center_lat_lon``, ``crs``, ``grid``,
        ``counts`` (buildings, facets, triangles, positions and poses, valid ones), ``sources`` and ``seconds``.

    Raises
    ------
    CityGeoError
        Both or neither centre given, bad sizes or grid options, unreadable sources, an AOI that misses the
        data (with a hint where the latitude and longitude look swapped), or an output folder that is not a
        bundle.
    """
    t0 = time.perf_counter()
    size = renamed_argument(size_m, size, "size_m", "size", "build_aoi")
    check_output(out, list(sources))
    plot_format = check_format(plot_format)
    if (center is None) == (center_xy is None):
        raise CityGeoError("give the AOI centre either as --center LAT,LON or as --center-xy X,Y")
    options = (options or GridOptions()).checked()
    preset, margin, terrain = options.preset, float(options.margin), options.terrain
    size = check_size(size or grid_preset(preset).size)
    center, center_xy = (None if c is None else check_pair(c, w) for c, w in ((center, "center"),
                                                                            (center_xy, "center_xy")))
    grid = options.grid()
    paths = [Path(p) for p in sources]
    city = load_sources(paths, options.crs)
    if not city.buildings:
        skipped: Counter[str] = Counter()
        for src in city.sources:
            skipped.update(src.skipped)
        raise CityGeoError(f"no buildings in {', '.join(map(str, paths))}{skipped_note(skipped)}")

    if center is not None:
        lat, lon = center
        note = _swapped_center_note(city, lat, lon, size)
        if not (-90 <= lat <= 90 and -180 <= lon <= 180):
            raise CityGeoError(f"--center {lat},{lon} is not a WGS84 latitude,longitude{note}")
        cx, cy = from_wgs84(city.crs).transform(lon, lat)
        _check_overlap(city, (cx - size[0] / 2, cy - size[1] / 2), size, note)
    else:
        cx, cy = center_xy  # type: ignore[misc]
    origin = (cx - size[0] / 2, cy - size[1] / 2)
    return aoi_from_city(city, out, origin=origin, size=size, grid=grid, preset=preset, margin=margin,
                         terrain=terrain, sources=[_source_entry(p, s) for p, s in
                                                   zip(paths, city.sources, strict=False)],
                         plot=plot, plot_format=plot_format, t0=t0, center=(cx, cy))


def aoi_from_city(city: City, out: str | Path, *, origin: tuple[float, float], size: tuple[float, float],
                  grid: GridSpec, preset: str = "paper", margin: float = DEFAULT_MARGIN_M, terrain: str = "flat",
                  sources: list[dict[str, Any]] | None = None, plot: bool = False, t0: float | None = None,
                  extra: dict[str, Any] | None = None, center: tuple[float, float] | None = None,
                  plot_format: str = "png", pose_area: tuple[float, float, float, float] | None = None
                  ) -> dict[str, Any]:
    """Build the AOI bundle of the box at ``origin`` (model CRS) with ``size`` from a loaded city.

    The second half of :func:`build_aoi`, for callers that have the city already (``citygeo tiles``).
    ``sources`` are the ``aoi.json`` source entries; ``extra`` keys are added to ``aoi.json``.
    ``pose_area`` (MINX, MINY, MAXX, MAXY): poses outside it are invalid, reason ``outside_area`` (a tile
    of ``citygeo tiles --clip`` that reaches past the requested area).
    """
    t0 = time.perf_counter() if t0 is None else t0
    check_output(out)
    cx, cy = center if center is not None else (origin[0] + size[0] / 2, origin[1] + size[1] / 2)
    box = _check_overlap(city, origin, size)
    footprints = np.array([b.footprint for b in city.buildings], dtype=object)
    keep = shapely.intersects(footprints, box.buffer(margin, join_style="mitre"))
    in_aoi = shapely.intersects(footprints, box)
    if not keep.any():
        raise CityGeoError(f"no buildings within {margin:g} m of the AOI {_fmt_box(box.bounds)}")
    crop = city.select(keep)
    in_aoi = in_aoi[keep]

    mesh, z_ref, ground_fn = _local_mesh(crop, origin, size, margin, terrain)
    poses = pose_grid(origin, size, grid)
    inside = inside_buildings(crop, poses["x"].to_numpy(), poses["y"].to_numpy())
    poses["valid"] = ~inside
    poses["reason"] = np.where(inside, "inside_building", "")
    if pose_area is not None:
        px, py = poses["x"].to_numpy(), poses["y"].to_numpy()
        outside = (px < pose_area[0]) | (py < pose_area[1]) | (px > pose_area[2]) | (py > pose_area[3])
        poses.loc[outside & ~inside, "reason"] = "outside_area"
        poses.loc[outside, "valid"] = False
    if ground_fn is not None:
        local_x, local_y = poses["x"].to_numpy() - origin[0], poses["y"].to_numpy() - origin[1]
        poses["z"] = ground_fn(local_x, local_y) + grid.camera_height

    n_pos = poses.drop_duplicates(["split", "ix", "iy"])
    counts = {
        "buildings": len(crop.buildings),
        "buildings_in_aoi": int(in_aoi.sum()),
        "facets": int(mesh.n_facets),
        "triangles": len(mesh.triangles),
        "positions": len(n_pos),
        "positions_valid": int(n_pos["valid"].sum()),
        "train_poses": int((poses["split"] == "train").sum()),
        "test_poses": int((poses["split"] == "test").sum()),
        "train_poses_valid": int((poses["valid"] & (poses["split"] == "train")).sum()),
        "test_poses_valid": int((poses["valid"] & (poses["split"] == "test")).sum()),
    }
    lon, lat = to_wgs84(city.crs).transform(cx, cy)
    meta: dict[str, Any] = {
        "format": "citygeo-aoi",
        "version": 1,
        "crs": crs_label(city.crs),
        "crs_wkt": city.crs.to_wkt(),
        "origin": [float(origin[0]), float(origin[1])],
        "size": [float(size[0]), float(size[1])],
        "center": [float(cx), float(cy)],
        "center_lat_lon": [float(lat), float(lon)],
        "center_wgs84": [float(lat), float(lon)],  # the older name of center_lat_lon
        "margin": float(margin),
        "terrain": terrain,
        "z_offset": float(z_ref),
        "preset": preset,
        "grid": grid.as_dict(),
        "mesh": {"file": MESH_NPZ, "ground_facet": int(mesh.ground_facet), "coordinates": "local",
                 "local_origin": [float(origin[0]), float(origin[1]), float(z_ref)]},
        "sources": list(sources or []),
        "counts": counts,
        "seconds": None,
        **(extra or {}),
    }
    with output_dir(out, AOI_KIND) as tmp:
        mesh.save(tmp / MESH_NPZ)
        _write_ply(mesh, tmp / MESH_PLY)
        buildings = _buildings_frame(crop, in_aoi)
        write_geoparquet(buildings, tmp / BUILDINGS)
        write_geoparquet(with_heading(_poses_frame(poses, city.crs)), tmp / POSES)
        if plot:
            sampling_map(buildings, poses, meta, tmp / f"sampling_map.{check_format(plot_format)}")
        meta["seconds"] = round(time.perf_counter() - t0, 3)
        write_json(tmp / AOI_JSON, meta)
    return meta


def _check_overlap(city: City, origin: tuple[float, float], size: tuple[float, float], note: str = ""
                   ) -> shapely.Polygon:
    """The AOI box; a :class:`CityGeoError` (with ``note``) when it misses the data's extent."""
    box = shapely.box(origin[0], origin[1], origin[0] + size[0], origin[1] + size[1])
    extent = city.extent()
    if not box.intersects(shapely.box(*extent)):
        raise CityGeoError(
            f"the AOI {_fmt_box(box.bounds)} does not overlap the data {_fmt_box(extent)} "
            f"({crs_label(city.crs)}); check --center / --center-xy and the CRS{note}")
    return box


def _swapped_center_note(city: City, lat: float, lon: float, size: tuple[float, float]) -> str:
    """:func:`citygeo.crs.swapped_note` where the AOI centred at (lat, lon) read the other way round (latitude
    ``lon``, longitude ``lat``) would overlap the data, else ``""``."""
    if city.crs is None or not (-90 <= lon <= 90 and -180 <= lat <= 180):
        return ""
    pt = wgs84_point_in(city.crs, lat=lon, lon=lat)
    if pt is None:
        return ""
    cx, cy = pt
    box = shapely.box(cx - size[0] / 2, cy - size[1] / 2, cx + size[0] / 2, cy + size[1] / 2)
    if not box.intersects(shapely.box(*city.extent())):
        return ""
    return swapped_note("--center", "LAT,LON (latitude first)", f"{lon},{lat}")


def _fmt_box(b: tuple[float, ...]) -> str:
    return f"[{b[0]:.0f}, {b[1]:.0f}, {b[2]:.0f}, {b[3]:.0f}]"


def _source_entry(path: Path, info: Any) -> dict[str, Any]:
    return {"path": str(path), "sha256": sha256(path), "format": info.format, "version": info.version,
            "counts": info.counts, "skipped": info.skipped, "repaired": info.repaired}


def inside_buildings(city: City, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Positions on or inside any footprint (vectorized; each distinct position tested once)."""
    codes, uniq = pd.factorize(np.asarray(x, float) + 1j * np.asarray(y, float))  # hashing, not sorting
    union = shapely.union_all([b.footprint for b in city.buildings])
    shapely.prepare(union)
    return shapely.intersects_xy(union, uniq.real, uniq.imag)[codes]


def _local_mesh(city: City, origin: tuple[float, float], size: tuple[float, float], margin: float,
                terrain: str) -> tuple[Mesh, float, Any]:
    """Building triangles in local coordinates, ground surfaces replaced by one ground mesh.

    Returns the mesh, the z offset subtracted, and (for ``keep``) the ground height function.
    """
    tri_keep = city.facet_class[city.tri_facet] != SurfaceClass.GROUND  # they z-fight with the ground plane
    tris = city.triangles[tri_keep]
    tri_facet = city.tri_facet[tri_keep]
    # Drop the ground facets and renumber the rest densely.
    facet_used = np.zeros(city.n_facets, bool)
    facet_used[tri_facet] = True
    new_fid = np.cumsum(facet_used) - 1
    facet_building = city.facet_building[facet_used]
    facet_class = city.facet_class[facet_used]
    tri_facet = new_fid[tri_facet]
    tri_building = facet_building[tri_facet]
    # One vertex per (vertex, building): buildings sharing a wall may move by different amounts.
    pairs = np.column_stack([tris.ravel(), np.repeat(tri_building, 3)])
    uniq, inverse = np.unique(pairs, axis=0, return_inverse=True)
    verts = city.vertices[uniq[:, 0]].copy()
    ground_z = np.array([b.ground_z for b in city.buildings])
    half = max(size) / 2 + margin + GROUND_EXTENT_M
    cx, cy = origin[0] + size[0] / 2, origin[1] + size[1] / 2
    ground_fn = None
    if terrain == "flat":
        verts[:, 2] -= ground_z[uniq[:, 1]]
        z_ref = 0.0
        g_verts = np.array([[cx - half, cy - half, 0], [cx + half, cy - half, 0], [cx + half, cy + half, 0],
                            [cx - half, cy + half, 0]], float)
        g_tris = np.array([[0, 1, 2], [0, 2, 3]])
    else:
        z_ref = float(ground_z.min())
        g_verts, g_tris, ground_fn = _terrain_mesh(city, (cx, cy), half, z_ref, origin)
    verts[:, 2] -= z_ref
    verts[:, 0] -= origin[0]
    verts[:, 1] -= origin[1]
    g_verts = g_verts - np.array([origin[0], origin[1], 0.0])
    ground_facet = len(facet_building)
    mesh = Mesh(
        vertices=np.concatenate([verts, g_verts]).astype(np.float32),
        triangles=np.concatenate([inverse.reshape(-1, 3), g_tris + len(verts)]).astype(np.int32),
        tri_facet=np.concatenate([tri_facet, np.full(len(g_tris), ground_facet)]).astype(np.int32),
        facet_building=np.concatenate([facet_building, [-1]]).astype(np.int32),
        facet_class=np.concatenate([facet_class, [SurfaceClass.GROUND]]).astype(np.uint8),
        ground_facet=ground_facet,
    )
    return mesh, z_ref, ground_fn


def _terrain_mesh(city: City, centre: tuple[float, float], half: float, z_ref: float,
                  origin: tuple[float, float]) -> tuple[np.ndarray, np.ndarray, Any]:
    """A ground TIN (10 m lattice, or 401 x 401 points when wider than 4 km: the usual case with the 5 km
    ground extent), interpolated from the buildings' ground heights."""
    from scipy.interpolate import LinearNDInterpolator, NearestNDInterpolator

    pts = np.array([b.footprint.representative_point().coords[0] for b in city.buildings])
    z = np.array([b.ground_z for b in city.buildings])
    planar = len(pts) >= 3 and np.linalg.matrix_rank(pts - pts.mean(0)) == 2
    lin = LinearNDInterpolator(pts, z) if planar else None
    near = NearestNDInterpolator(pts, z)

    def height(x: np.ndarray, y: np.ndarray) -> np.ndarray:
        q = np.column_stack([x, y])
        h = lin(q) if lin is not None else np.full(len(q), np.nan)
        bad = ~np.isfinite(h)
        h[bad] = near(q[bad])
        return h

    cx, cy = centre
    inner = np.arange(-half, half + 1e-6, 10.0) if half < 2000 else np.linspace(-half, half, 401)
    xs = cx + inner
    ys = cy + inner
    gx, gy = np.meshgrid(xs, ys)
    gz = height(gx.ravel(), gy.ravel()) - z_ref
    verts = np.column_stack([gx.ravel(), gy.ravel(), gz])
    n = len(xs)
    i, j = np.meshgrid(np.arange(n - 1), np.arange(n - 1))
    a = (j * n + i).ravel()
    tris = np.concatenate([np.column_stack([a, a + 1, a + n + 1]), np.column_stack([a, a + n + 1, a + n])])

    def local_height(lx: np.ndarray, ly: np.ndarray) -> np.ndarray:
        return height(lx + origin[0], ly + origin[1]) - z_ref

    return verts, tris, local_height


def _write_ply(mesh: Mesh, path: Path) -> None:
    import trimesh

    colors = np.array([[200, 200, 200, 255], [214, 180, 140, 255], [180, 60, 60, 255], [90, 140, 90, 255]],
                      np.uint8)
    tm = trimesh.Trimesh(mesh.vertices, mesh.triangles, process=False,
                         face_colors=colors[mesh.facet_class[mesh.tri_facet]])
    tm.export(path)


def _buildings_frame(city: City, in_aoi: np.ndarray):  # -> GeoDataFrame
    import geopandas as gpd

    return gpd.GeoDataFrame(
        {
            "building_id": np.array([b.id for b in city.buildings], np.int32),
            "source_id": [b.source_id for b in city.buildings],
            "source": [b.attributes.get("source_file", "") for b in city.buildings],
            "height": np.array([b.height for b in city.buildings]),
            "ground_z": np.array([b.ground_z for b in city.buildings]),
            "parts": np.array([b.parts for b in city.buildings], np.int32),
            "in_aoi": np.asarray(in_aoi, bool),
        },
        geometry=[b.footprint for b in city.buildings],
        crs=city.crs,
    )


def _poses_frame(poses: pd.DataFrame, crs: CRS):  # -> GeoDataFrame
    import geopandas as gpd

    return gpd.GeoDataFrame(poses, geometry=shapely.points(poses["x"].to_numpy(), poses["y"].to_numpy()),
                            crs=crs)
