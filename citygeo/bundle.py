"""The AOI bundle: the folder ``citygeo aoi`` writes and ``citygeo render`` reads.

Layout::

    DIR/aoi.json          CRS, origin, size, grid spec, sources (path, sha256, format, counts, skipped), counts
    DIR/mesh.npz          canonical mesh in local AOI coordinates (x - origin_x, y - origin_y, z above ground):
                          vertices (N, 3) float32, triangles (M, 3) int32, tri_facet (M,) int32,
                          facet_building (F,) int32 (-1 for the ground), facet_class (F,) uint8
                          (citygeo.city.SurfaceClass), ground_facet () int32
    DIR/mesh.ply          the same mesh for viewers (MeshLab, Blender, QGIS 3D)
    DIR/buildings.parquet GeoParquet footprints: building_id, source_id, source, height, ground_z, parts, in_aoi
    DIR/poses.parquet     GeoParquet points: pose, split, ix, iy, iyaw, ipitch, x, y, z, yaw_deg, heading_deg,
                          pitch_deg, valid, reason (WKB geometry, see citygeo.geoparquet)

``aoi.json`` is written last: a folder without it is not a bundle. The whole folder is built in a
temporary sibling and moved into place, so an interrupted run never leaves a bundle that looks complete.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

if TYPE_CHECKING:
    import geopandas as gpd

from citygeo.errors import CityGeoError
from citygeo.io import OutputKind

AOI_JSON = "aoi.json"
MESH_NPZ = "mesh.npz"
MESH_PLY = "mesh.ply"
BUILDINGS = "buildings.parquet"
POSES = "poses.parquet"
BUNDLE_FILES = (AOI_JSON, MESH_NPZ, BUILDINGS, POSES)
SAMPLING_MAP = "sampling_map.png"
SAMPLING_MAPS = tuple(f"sampling_map.{fmt}" for fmt in ("png", "pdf", "svg"))  # aoi --format png|pdf|svg
GPKG_FILES = ("poses.gpkg", "buildings.gpkg")  # aoi/tiles --format gpkg: GeoPackage copies of the two tables


def is_bundle(folder: Path) -> bool:
    """Whether ``folder`` holds an AOI bundle (by its ``aoi.json``; bundles made before output markers)."""
    meta = json.loads((Path(folder) / AOI_JSON).read_text())
    return isinstance(meta, dict) and meta.get("format") == "citygeo-aoi"


AOI_KIND = OutputKind("aoi", "an AOI bundle", (*BUNDLE_FILES, MESH_PLY, *SAMPLING_MAPS, *GPKG_FILES), legacy=is_bundle)
"""The output rule's kind of a bundle folder (:mod:`citygeo.io`): a rebuild replaces a bundle only when it
holds nothing but these."""


@dataclass
class Mesh:
    """A triangle mesh in local AOI coordinates with a facet per triangle."""

    vertices: np.ndarray
    triangles: np.ndarray
    tri_facet: np.ndarray
    facet_building: np.ndarray
    facet_class: np.ndarray
    ground_facet: int

    @property
    def n_facets(self) -> int:
        return len(self.facet_building)

    def save(self, path: Path) -> None:
        with open(path, "wb") as f:
            np.savez_compressed(
                f,
                vertices=self.vertices.astype(np.float32),
                triangles=self.triangles.astype(np.int32),
                tri_facet=self.tri_facet.astype(np.int32),
                facet_building=self.facet_building.astype(np.int32),
                facet_class=self.facet_class.astype(np.uint8),
                ground_facet=np.int32(self.ground_facet),
            )

    @staticmethod
    def load(path: Path) -> Mesh:
        with np.load(path) as z:
            return Mesh(z["vertices"], z["triangles"], z["tri_facet"], z["facet_building"], z["facet_class"],
                        int(z["ground_facet"]))


@dataclass
class Bundle:
    """An AOI bundle opened for reading."""

    root: Path
    meta: dict[str, Any]

    @property
    def origin(self) -> tuple[float, float]:
        return tuple(self.meta["origin"])  # type: ignore[return-value]

    @property
    def size(self) -> tuple[float, float]:
        return tuple(self.meta["size"])  # type: ignore[return-value]

    def mesh(self) -> Mesh:
        return Mesh.load(self.root / MESH_NPZ)

    def poses(self) -> gpd.GeoDataFrame:
        import geopandas as gpd

        return gpd.read_parquet(self.root / POSES)

    def buildings(self) -> gpd.GeoDataFrame:
        import geopandas as gpd

        return gpd.read_parquet(self.root / BUILDINGS)


def read_bundle(path: str | Path) -> Bundle:
    """Open an AOI bundle folder (``citygeo aoi``, :func:`citygeo.build_aoi`).

    Parameters
    ----------
    path : str or Path
        The bundle folder (holding ``aoi.json``, the mesh, ``poses.parquet`` and ``buildings.parquet``).

    Returns
    -------
    Bundle
        The bundle's metadata (``meta``: its ``aoi.json``), origin, size, mesh, poses and footprints, read
        lazily where large.

    Raises
    ------
    CityGeoError
        The folder is missing, incomplete (an interrupted build) or not a bundle.
    """
    root = Path(path)
    if not root.is_dir():
        raise CityGeoError(f"{root}: no such AOI bundle (build one with `citygeo aoi`)")
    missing = [f for f in BUNDLE_FILES if not (root / f).is_file()]
    if missing:
        raise CityGeoError(f"{root}: incomplete AOI bundle, missing {', '.join(missing)} "
                           "(rebuild it with `citygeo aoi`)")
    try:
        meta = json.loads((root / AOI_JSON).read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise CityGeoError(f"{root / AOI_JSON}: unreadable ({exc})") from exc
    if meta.get("format") != "citygeo-aoi":
        raise CityGeoError(f"{root / AOI_JSON}: not a citygeo AOI bundle")
    return Bundle(root, meta)
