"""Small synthetic datasets in the real store format, for the learn tests.

The "city" is a ring of towers around the AOI plus a few inside it. A view draws each tower within the
field of view as a vertical bar: its column follows the tower's bearing relative to the camera's yaw, its
width and height shrink with distance, the horizon moves with pitch, nearer towers hide farther ones. So
every image is a deterministic, smooth function of the pose (x, y, yaw, pitch), as a rendering is, and a
small CNN can learn it and interpolate between grid poses.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pandas as pd

from citygeo.grid import pose_grid
from citygeo.settings import GridSpec
from render.store import DEPTH_MAX, POSES, RENDER_JSON, create_arrays

ORIGIN = (1000.0, 2000.0)


def towers(size: tuple[float, float], n_ring: int = 11, seed: int = 7) -> np.ndarray:
    """(n, 4) towers: x, y (local), radius, height."""
    rng = np.random.default_rng(seed)
    cx, cy = size[0] / 2, size[1] / 2
    r = 0.9 * max(size) + 20
    ang = np.linspace(0, 2 * np.pi, n_ring, endpoint=False) + rng.uniform(0, 0.3, n_ring)
    ring = np.stack([cx + r * np.cos(ang) * rng.uniform(0.8, 1.2, n_ring),
                     cy + r * np.sin(ang) * rng.uniform(0.8, 1.2, n_ring),
                     rng.uniform(6, 14, n_ring), rng.uniform(15, 45, n_ring)], 1)
    inner = np.array([[0.3 * size[0] + 3, 0.62 * size[1] + 3, 2.0, 12.0],
                      [0.71 * size[0] + 3, 0.27 * size[1] + 3, 2.5, 20.0]])
    return np.concatenate([ring, inner])


def render_views(local_xy: np.ndarray, yaw_deg: np.ndarray, pitch_deg: np.ndarray, size: tuple[float, float],
                 width: int, height: int, fov_deg: float = 90.0, depth_far: float = 200.0
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Edges, faces (uint8) and depth (uint16) images, each (n, height, width)."""
    n = len(yaw_deg)
    t = towers(size)
    focal = (width / 2) / np.tan(np.deg2rad(fov_deg / 2))
    cols = np.arange(width) + 0.5
    rows = np.arange(height)[:, None] + 0.5
    faces = np.zeros((n, height, width), np.uint8)
    depth = np.full((n, height, width), DEPTH_MAX, np.uint16)
    for i in range(n):
        x, y = local_xy[i]
        dx, dy = t[:, 0] - x, t[:, 1] - y
        dist = np.maximum(np.hypot(dx, dy), 1.0)
        rel = (np.rad2deg(np.arctan2(dy, dx)) - yaw_deg[i] + 180.0) % 360.0 - 180.0
        horizon = height / 2 + focal * np.tan(np.deg2rad(pitch_deg[i]))
        zbuf = np.full((height, width), np.inf)
        for k in np.argsort(-dist):
            if abs(rel[k]) > fov_deg / 2 + 20:
                continue
            c = width / 2 - focal * np.tan(np.deg2rad(np.clip(rel[k], -80, 80)))
            half = max(focal * t[k, 2] / dist[k], 0.6)
            top = horizon - focal * (t[k, 3] - 1.7) / dist[k]
            bottom = horizon + focal * 1.7 / dist[k]
            m = (np.abs(cols - c) <= half)[None, :] & (rows >= top) & (rows <= bottom)
            zbuf[m] = dist[k]
        hit = np.isfinite(zbuf)
        faces[i] = hit
        depth[i][hit] = np.rint(np.minimum(zbuf[hit] / depth_far, 1.0) * DEPTH_MAX).astype(np.uint16)
    # edges: boundaries between different surfaces (tower/sky or tower/tower depth change)
    d = depth.astype(np.int64)
    e = np.zeros_like(faces)
    e[:, :, 1:] |= (d[:, :, 1:] != d[:, :, :-1]).astype(np.uint8)
    e[:, 1:, :] |= (d[:, 1:, :] != d[:, :-1, :]).astype(np.uint8)
    return e, faces, depth


def make_dataset(root: Path, size: tuple[float, float] = (40.0, 40.0), step: float = 10.0,
                 yaw_step: float = 30.0, pitch: tuple[float, ...] = (0.0, 6.0), width: int = 64, height: int = 48,
                 invalid_every: int = 7, drop_channels: tuple[str, ...] = (), chunk_views: int = 64,
                 all_invalid: bool = False, aoi_dir: Path | None = None) -> Path:
    """Write a synthetic dataset folder (images.zarr, poses.parquet, render.json) and return it.

    Every ``invalid_every``-th pose is marked invalid (not rendered, ``view = -1``, as the renderer does
    for a camera inside a building) and every ``invalid_every + 1``-th rendered one invalid for too few
    edges, so view selection is exercised.
    """
    root = Path(root)
    root.mkdir(parents=True, exist_ok=True)
    grid = GridSpec(step=step, yaw_step=yaw_step, pitch=tuple(pitch))
    poses = pose_grid(ORIGIN, size, grid)
    n = len(poses)
    rendered = np.ones(n, bool)
    if invalid_every:
        rendered[::invalid_every] = False
    view = np.full(n, -1, np.int64)
    view[rendered] = np.arange(rendered.sum())
    valid = rendered.copy()
    reason = np.where(rendered, "", "inside_building").astype(object)
    if invalid_every:
        few = np.flatnonzero(rendered)[:: invalid_every + 1]
        valid[few] = False
        reason[few] = "few_edges"
    if all_invalid:
        valid[:] = False
        reason[:] = "few_edges"
    local = np.stack([poses["x"].to_numpy() - ORIGIN[0], poses["y"].to_numpy() - ORIGIN[1]], 1)
    sel = np.flatnonzero(rendered)
    e, f, d = render_views(local[sel], poses["yaw_deg"].to_numpy()[sel], poses["pitch_deg"].to_numpy()[sel],
                           size, width, height)
    group = create_arrays(root, len(sel), width, height, chunk_views=chunk_views, overwrite=True)
    for name, arr in (("edges", e), ("faces", f), ("depth", d)):
        if name in drop_channels:
            del group[name]
        else:
            group[name][:] = arr
    poses = poses.assign(valid=valid, reason=reason, view=view,
                         edge_count=np.where(rendered, 12, 0).astype(np.int32),
                         sky_top_fraction=np.where(rendered, 1.0, 0.0))
    poses["split"] = poses["split"].astype(str)
    pd.DataFrame(poses).to_parquet(root / POSES)
    aoi = {"format": "citygeo-aoi", "origin": list(ORIGIN), "size": list(size), "crs": "EPSG:25833",
           "grid": {"step": step, "yaw_step": yaw_step, "pitch": list(pitch), "camera_height": 1.7}}
    meta = {"width": width, "height": height, "depth_far": 200.0, "views": int(len(sel)),
            "channels": [c for c in ("edges", "faces", "depth") if c not in drop_channels],
            "aoi": aoi, "synthetic": True}
    if aoi_dir is not None:
        meta["aoi_dir"] = str(aoi_dir)
    (root / RENDER_JSON).write_text(json.dumps(meta, indent=2))
    return root
