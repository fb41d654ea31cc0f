"""AOI bundles for the render tests: constructed scenes with known answers, and the real Berlin sample.

``make_bundle(root, mesh, poses)`` writes a bundle folder in the format of :mod:`citygeo.bundle` from a
:class:`~citygeo.bundle.Mesh` and a pose table; the scene builders make meshes from quads (two
triangles each, one facet per quad unless told otherwise) on a ground plane.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd

from citygeo.bundle import AOI_JSON, BUILDINGS, MESH_NPZ, POSES, Mesh
from citygeo.city import SurfaceClass
from citygeo.io import write_json
from citygeo.settings import BERLIN_SAMPLE, SAMPLE_CENTER_XY

ROOT = Path(__file__).resolve().parents[2]
SAMPLE = BERLIN_SAMPLE
BERLIN_CENTER = SAMPLE_CENTER_XY
"""The tests' AOI centre in the Berlin sample (EPSG:25833): the demo's (citygeo.settings)."""
_CACHE: dict[str, Path] = {}


class MeshBuilder:
    """Quads to a bundle mesh; every quad is split into two triangles along its first diagonal."""

    def __init__(self) -> None:
        self.verts: list[np.ndarray] = []
        self.tris: list[list[int]] = []
        self.tri_facet: list[int] = []
        self.facet_building: list[int] = []
        self.facet_class: list[int] = []

    def facet(self, building: int, cls: SurfaceClass = SurfaceClass.WALL) -> int:
        self.facet_building.append(building)
        self.facet_class.append(int(cls))
        return len(self.facet_building) - 1

    def quad(self, corners: np.ndarray, facet: int | tuple[int, int]) -> None:
        """Corners in order around the quad; ``facet`` may give each triangle its own facet."""
        base = len(self.verts)
        self.verts.extend(np.asarray(corners, float))
        fa, fb = (facet, facet) if isinstance(facet, int) else facet
        self.tris += [[base, base + 1, base + 2], [base, base + 2, base + 3]]
        self.tri_facet += [fa, fb]

    def box(self, x0: float, y0: float, x1: float, y1: float, height: float, building: int) -> None:
        """A building: four walls and a flat roof, one facet each."""
        c = [(x0, y0), (x1, y0), (x1, y1), (x0, y1)]
        for (ax, ay), (bx, by) in zip(c, c[1:] + c[:1], strict=True):
            self.quad([[ax, ay, 0], [bx, by, 0], [bx, by, height], [ax, ay, height]], self.facet(building))
        self.quad([[x, y, height] for x, y in c], self.facet(building, SurfaceClass.ROOF))

    def ground(self, half: float = 5000.0) -> int:
        g = self.facet(-1, SurfaceClass.GROUND)
        self.quad([[-half, -half, 0], [half, -half, 0], [half, half, 0], [-half, half, 0]], g)
        return g

    def mesh(self) -> Mesh:
        ground = self.facet_class.index(int(SurfaceClass.GROUND)) if int(SurfaceClass.GROUND) in \
            self.facet_class else -1
        return Mesh(np.array(self.verts, np.float32), np.array(self.tris, np.int32),
                    np.array(self.tri_facet, np.int32), np.array(self.facet_building, np.int32),
                    np.array(self.facet_class, np.uint8), ground)


def wall_mesh(distance: float = 20.0, width: float = 30.0, height: float = 15.0, split_facets: bool = False
              ) -> Mesh:
    """One rectangular wall at x = distance (facing the origin), two triangles; plus the ground."""
    b = MeshBuilder()
    f = b.facet(0)
    facet = (f, b.facet(0)) if split_facets else f
    b.quad([[distance, -width / 2, 0], [distance, width / 2, 0], [distance, width / 2, height],
            [distance, -width / 2, height]], facet)
    b.ground()
    return b.mesh()


def street_mesh() -> Mesh:
    """A street along +x (y in [-8, 8]) between two rows of buildings of different heights."""
    b = MeshBuilder()
    heights = [12, 18, 9, 22, 15, 11, 19, 14]
    k = 0
    for side in (-1, 1):
        for i in range(4):
            x0 = 10 + i * 22
            h = heights[k]
            if side < 0:
                b.box(x0, -28, x0 + 18, -8, h, k)
            else:
                b.box(x0, 8, x0 + 18, 28, h, k)
            k += 1
    b.ground()
    return b.mesh()


def poses_frame(rows: list[dict], origin: tuple[float, float] = (0.0, 0.0)) -> pd.DataFrame:
    """A pose table from dicts with x, y (local), yaw_deg, pitch_deg and optionally z, valid, split."""
    df = pd.DataFrame(rows)
    n = len(df)
    df["x"] = df["x"] + origin[0]
    df["y"] = df["y"] + origin[1]
    for col, default in (("z", 1.7), ("valid", True), ("split", "train"), ("reason", "")):
        if col not in df:
            df[col] = default
    df["reason"] = np.where(df["valid"], df["reason"], np.where(df["reason"] == "", "inside_building",
                                                                df["reason"]))
    df.insert(0, "pose", np.arange(n, dtype=np.int64))
    for col in ("ix", "iy", "iyaw", "ipitch"):
        if col not in df:
            df[col] = np.zeros(n, np.int32)
    df["split"] = pd.Categorical(df["split"], categories=["train", "test"])
    return df[["pose", "split", "ix", "iy", "iyaw", "ipitch", "x", "y", "z", "yaw_deg", "pitch_deg", "valid",
               "reason"]]


def make_bundle(root: Path, mesh: Mesh, poses: pd.DataFrame, origin: tuple[float, float] = (0.0, 0.0),
                size: tuple[float, float] = (100.0, 100.0), preset: str | None = "paper") -> Path:
    """Write an AOI bundle folder (aoi.json last) and return it."""
    import geopandas as gpd
    import shapely

    root = Path(root)
    root.mkdir(parents=True, exist_ok=True)
    mesh.save(root / MESH_NPZ)
    gpd.GeoDataFrame({"building_id": np.zeros(0, np.int32)}, geometry=[], crs="EPSG:25833").to_parquet(
        root / BUILDINGS)
    gpd.GeoDataFrame(poses, geometry=shapely.points(poses["x"].to_numpy(), poses["y"].to_numpy()),
                     crs="EPSG:25833").to_parquet(root / POSES)
    write_json(root / AOI_JSON, {
        "format": "citygeo-aoi", "version": 1, "crs": "EPSG:25833", "origin": list(origin), "size": list(size),
        "preset": preset, "grid": {"step": 10.0, "yaw_step": 30.0, "pitch": [0.0], "camera_height": 1.7},
        "counts": {"facets": mesh.n_facets, "triangles": len(mesh.triangles)},
    })
    return root


def berlin_bundle(tmp_path_factory: object) -> Path:
    """A small AOI of the real Berlin sample (built once per test session): 40 x 40 m, step 10 m, yaw every
    30 deg, pitch 0/6/12, so ~400 grid poses; the buildings within 300 m are all in the scene."""
    if "berlin" not in _CACHE:
        from citygeo.aoi import GridOptions, build_aoi

        out = tmp_path_factory.mktemp("render_aoi") / "berlin"  # type: ignore[attr-defined]
        build_aoi([SAMPLE], out, center_xy=BERLIN_CENTER, size_m=(40.0, 40.0),
                  options=GridOptions(preset="paper", step=10.0, yaw_step=30.0, pitch=(0.0, 6.0, 12.0)))
        _CACHE["berlin"] = out
    return _CACHE["berlin"]


def city_scene(aoi: Path) -> object:
    """The Mitsuba scene of an AOI bundle on the default variant (:class:`render.scene.CityScene`)."""
    from citygeo.bundle import read_bundle
    from render.scene import CityScene
    from render.variant import setup_variant

    setup_variant(None)
    return CityScene(read_bundle(aoi).mesh())
