"""Photo-like degradations of one rendered view (``citygeo corrupt``'s newer steps, :mod:`render.corrupt`).

Each works on one view's (h, w) images in place or returns new ones; all draw from the generator given:

* :func:`distort` — **radial distortion** ``k1`` (Brown-Conrady, as :mod:`render.camera`): every pixel of
  the distorted image takes the rendered pixel its ray came from (nearest); pixels whose ray left the
  rendered view (barrel, ``k1 < 0``, near the corners) are unknown.
* :func:`add_tree` — a **tree**: a trunk from the lower part of the image up into a crown (an ellipse),
  in front of everything: faces and edges cleared inside, its outline drawn as edges (what an edge
  detector sees), depth ``TREE_DEPTH_M``, and its pixels **unknown** (a segmenter labels them vegetation).
* :func:`add_windows` — **window-grid clutter**: inside each facade region (a connected patch of faces of at
  least ``MIN_FACADE_PX`` pixels) a grid of window outlines drawn as edges; faces are unchanged.
* :func:`drop_vertical` — **missing vertical edges**: each vertical run of at least 3 edge pixels in a
  column (a facade corner, a wall's side) is removed with probability ``p``.
"""

from __future__ import annotations

import numpy as np

TREE_DEPTH_M = 8.0
TREE_CROWN_W = (0.08, 0.18)  # crown half-width, share of the image width
TREE_CROWN_H = (0.10, 0.25)  # crown half-height, share of the image height
TREE_BASE = (0.65, 0.98)  # trunk foot, share of the image height from the top
WINDOW_CELL_W = (0.05, 0.09)
WINDOW_CELL_H = (0.08, 0.14)
MIN_FACADE_PX = 64
UNDISTORT_STEPS = 8


def _undistort(r2: np.ndarray, k1: float) -> np.ndarray:
    """``g`` with ``g (1 + k1 g^2 r2) = 1`` (Newton from 1): a distorted radius times ``g`` is the pinhole's."""
    a = k1 * np.asarray(r2, np.float64)
    g = np.ones_like(a)
    for _ in range(UNDISTORT_STEPS):
        g = g - (g + a * g ** 3 - 1.0) / (1.0 + 3.0 * a * g * g)
    return g


def distortion_map(shape: tuple[int, int], fov_deg: float, k1: float) -> tuple[np.ndarray, np.ndarray]:
    """(h*w,) source pixel indices of a distorted image and (h*w,) bool: the source lies inside the view."""
    h, w = shape
    f = (w / 2) / np.tan(np.radians(fov_deg) / 2)
    u = (np.arange(w) + 0.5 - w / 2) / f
    v = (np.arange(h) + 0.5 - h / 2) / f
    uu, vv = np.meshgrid(u, v)
    g = _undistort(uu * uu + vv * vv, k1)
    sx = np.floor(uu * g * f + w / 2).astype(np.int64)
    sy = np.floor(vv * g * f + h / 2).astype(np.int64)
    inside = (sx >= 0) & (sx < w) & (sy >= 0) & (sy < h)
    return (np.clip(sy, 0, h - 1) * w + np.clip(sx, 0, w - 1)).ravel(), inside.ravel()


def distort(images: list[np.ndarray | None], fov_deg: float, k1: float) -> tuple[list[np.ndarray | None], np.ndarray]:
    """The (h, w) images seen through a lens with ``k1``, and the mask of pixels outside the rendered view."""
    first = next(a for a in images if a is not None)
    idx, inside = distortion_map(first.shape, fov_deg, k1)
    out = [None if a is None else a.ravel()[idx].reshape(a.shape) for a in images]
    return out, ~inside.reshape(first.shape)


def _outline(mask: np.ndarray) -> np.ndarray:
    """The pixels of ``mask`` with a 4-neighbour outside it (or on the image border)."""
    m = np.pad(mask, 1)
    inner = m[1:-1, 1:-1] & m[:-2, 1:-1] & m[2:, 1:-1] & m[1:-1, :-2] & m[1:-1, 2:]
    return mask & ~inner


def tree_mask(shape: tuple[int, int], rng: np.random.Generator) -> np.ndarray:
    """(h, w) bool: one tree, trunk and crown (see the module doc)."""
    h, w = shape
    cx = rng.uniform(0, w)
    base = rng.uniform(*TREE_BASE) * h
    rx, ry = rng.uniform(*TREE_CROWN_W) * w, rng.uniform(*TREE_CROWN_H) * h
    trunk_h = rng.uniform(0.10, 0.25) * h
    cy = base - trunk_h - ry * 0.8
    tw = max(1.0, rng.uniform(0.015, 0.035) * w)
    yy, xx = np.mgrid[0:h, 0:w] + 0.5
    crown = ((xx - cx) / rx) ** 2 + ((yy - cy) / ry) ** 2 <= 1.0
    trunk = (np.abs(xx - cx) <= tw / 2) & (yy >= cy) & (yy <= base)
    return crown | trunk


def add_tree(e: np.ndarray, f: np.ndarray | None, d: np.ndarray | None, unknown: np.ndarray, kinds: np.ndarray,
             rng: np.random.Generator, edge_value: int, depth_value: int | None, tree_kind: int) -> None:
    """Draw one tree into one view's images in place (see the module doc)."""
    t = tree_mask(e.shape, rng)
    e[t] = 0
    e[_outline(t)] = edge_value
    if f is not None:
        f[t] = 0
    if d is not None and depth_value is not None:
        d[t] = depth_value
    unknown[t] = 1
    kinds[t] = tree_kind


def add_windows(e: np.ndarray, f: np.ndarray, rng: np.random.Generator, edge_value: int) -> int:
    """Window outlines inside each facade region of one view (in place); returns the windows drawn."""
    from scipy.ndimage import binary_erosion, find_objects, label

    h, w = e.shape
    inner = binary_erosion(np.asarray(f) > 0, iterations=1)
    lab, n = label(inner)
    drawn = 0
    for k, sl in enumerate(find_objects(lab), start=1):
        if sl is None or int((lab[sl] == k).sum()) < MIN_FACADE_PX:
            continue
        cw = max(3, int(round(rng.uniform(*WINDOW_CELL_W) * w)))
        ch = max(4, int(round(rng.uniform(*WINDOW_CELL_H) * h)))
        ww, wh = max(2, int(round(cw * rng.uniform(0.4, 0.6)))), max(2, int(round(ch * rng.uniform(0.4, 0.6))))
        ys, xs = sl
        ox, oy = int(rng.integers(0, cw)), int(rng.integers(0, ch))
        for y0 in range(ys.start + oy, ys.stop - wh, ch):
            for x0 in range(xs.start + ox, xs.stop - ww, cw):
                y1, x1 = y0 + wh - 1, x0 + ww - 1
                if not (lab[y0, x0] == k and lab[y0, x1] == k and lab[y1, x0] == k and lab[y1, x1] == k):
                    continue
                e[y0, x0:x1 + 1] = edge_value
                e[y1, x0:x1 + 1] = edge_value
                e[y0:y1 + 1, x0] = edge_value
                e[y0:y1 + 1, x1] = edge_value
                drawn += 1
    return drawn


def drop_vertical(e: np.ndarray, p: float, rng: np.random.Generator, min_run: int = 3) -> int:
    """Remove each vertical run of at least ``min_run`` edge pixels with probability ``p`` (in place);
    returns the runs removed."""
    on = np.asarray(e) > 0
    h, _ = on.shape
    pad = np.zeros((h + 2, on.shape[1]), bool)
    pad[1:-1] = on
    diff = np.diff(pad.astype(np.int8), axis=0)
    starts_r, starts_c = np.nonzero(diff == 1)
    ends_r, ends_c = np.nonzero(diff == -1)
    # runs per column in order: nonzero orders by row, so sort both by (column, row)
    so = np.lexsort((starts_r, starts_c))
    eo = np.lexsort((ends_r, ends_c))
    starts_r, starts_c, ends_r = starts_r[so], starts_c[so], ends_r[eo]
    long = (ends_r - starts_r) >= min_run
    draw = rng.random(len(starts_r)) < p
    removed = 0
    for r0, r1, c in zip(starts_r[long & draw], ends_r[long & draw], starts_c[long & draw], strict=True):
        e[r0:r1, c] = 0
        removed += 1
    return removed
