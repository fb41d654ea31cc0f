"""Lean images and the validity figures of a view, from its per-pixel id and range.

Ids: facet ids ``0 .. F-1`` (the ground plane is one of them), sky ``F`` (see :mod:`render.scene`).

* **edges** (0/1): pixel ``(r, c)`` is an edge pixel when its id differs from that of its right neighbour
  ``(r, c+1)`` or of the one below ``(r+1, c)``. Every boundary between two ids - facet/facet, facet/sky,
  facet/ground, ground/sky, occlusion boundaries included - is thus drawn one pixel wide on its left/top
  side. Facets are merged coplanar polygons, so triangulation diagonals never show; there is no depth-jump
  rule.
* **faces** (0/1): building surfaces (a facet of a building, not of class ground); not ground, not sky.
* **depth**: range along the ray, clipped at ``depth_far`` and stored as ``round(range / depth_far *
  65535)`` in uint16; sky (and anything beyond ``depth_far``) is 65535.
* **edge count** (the paper's "fewer than 8 edges" rule): the number of distinct unordered id pairs
  ``{a, b}`` (sky and ground count as ids) that meet across at least ``MIN_PIXELS`` = 3 pixel adjacencies
  (4-neighbourhood: horizontally or vertically adjacent pixel pairs with ids a and b). A pair needs a few
  pixels so that a corner touched by a single pixel is not a visible model edge.
* **horizon**: whether the ground/sky pair (the horizon line) is one of the pairs counted in the edge count.
  The paper's model has no ground plane, so whether its horizon was an "edge" is unknown; the render setting
  ``horizon_edge`` (default: counted) decides whether the rule counts it.
* **sky_top_fraction**: the share of the top pixel row that is sky.
* **valid**: ``edge_count >= MIN_EDGES`` (8) and ``sky_top_fraction >= MIN_SKY_TOP`` (0.5); the reason of an
  invalid view is ``few_edges``, ``little_sky`` or both joined by ``+``. With ``horizon_edge`` off the count
  compared with ``MIN_EDGES`` is ``edge_count - horizon``.

:func:`lean_numpy` is the plain reference; :class:`JitLean` computes the same in Dr.Jit kernels on the
tracer's output (parallel, no per-pixel numpy pass): a kernel for edges, faces and depth, a compaction of
the pixel groups with a boundary and then of their boundary adjacencies, and an exact pair count with a
per-view hash table (scatter-min elects one key per slot, only the elected keys are counted there; the
rare keys that lost a slot are counted exactly in numpy).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from render.camera import Camera

MIN_PIXELS = 3
MIN_EDGES = 8
MIN_SKY_TOP = 0.5
DEPTH_MAX = 65535
TABLE_BITS = 11
"""Hash slots per view (2**11) for the edge count; only affects speed, never the count."""

EDGE_RULE = ("edge pixel: id differs from the right or the lower neighbour (left/top side of each boundary); "
             "edge count: distinct unordered id pairs (sky, ground count) across >= min_pixels adjacent "
             "pixel pairs (4-neighbourhood)")


@dataclass
class LeanBatch:
    """Lean images and figures of ``n`` views."""

    edges: np.ndarray  # (n, h, w) uint8 0/1
    faces: np.ndarray  # (n, h, w) uint8 0/1
    depth: np.ndarray  # (n, h, w) uint16 (or uint32 holding 16-bit values, cast when stored)
    edge_count: np.ndarray  # (n,) int32
    sky_top_fraction: np.ndarray  # (n,) float32
    horizon: np.ndarray | None = None  # (n,) bool: the ground/sky pair is among the counted pairs

    def __len__(self) -> int:
        return len(self.edge_count)


def quantize_depth(rng: np.ndarray, depth_far: float) -> np.ndarray:
    """Range (inf for sky) to uint16 depth values."""
    r = np.minimum(np.asarray(rng, np.float32), np.float32(depth_far))
    return np.floor(r * np.float32(DEPTH_MAX / depth_far) + np.float32(0.5)).astype(np.uint16)


def pair_counts(ids: np.ndarray) -> list[dict[tuple[int, int], int]]:
    """Per view, the number of adjacent pixel pairs across each unordered id pair (reference, slow)."""
    out = []
    for im in np.asarray(ids):
        pairs = [np.stack([im[:, :-1].ravel(), im[:, 1:].ravel()], 1),
                 np.stack([im[:-1, :].ravel(), im[1:, :].ravel()], 1)]
        p = np.concatenate(pairs)
        p = np.sort(p[p[:, 0] != p[:, 1]], axis=1)
        keys, counts = np.unique(p, axis=0, return_counts=True)
        out.append({(int(a), int(b)): int(c) for (a, b), c in zip(keys, counts, strict=True)})
    return out


def edge_image(ids: np.ndarray) -> np.ndarray:
    """(n, h, w) uint8 edges of (n, h, w) ids."""
    ids = np.asarray(ids)
    e = np.zeros(ids.shape, bool)
    e[..., :, :-1] |= ids[..., :, :-1] != ids[..., :, 1:]
    e[..., :-1, :] |= ids[..., :-1, :] != ids[..., 1:, :]
    return e.view(np.uint8)


def lean_numpy(ids: np.ndarray, rng: np.ndarray, face_of_id: np.ndarray, sky_id: int, depth_far: float,
               min_pixels: int = MIN_PIXELS, ground_id: int | None = None) -> LeanBatch:
    """Lean images from ids (n, h, w) and ranges (n, h, w; inf for sky) in numpy."""
    ids = np.asarray(ids, np.int64)
    counts = pair_counts(ids)
    edge_count = np.array([sum(c >= min_pixels for c in pc.values()) for pc in counts], np.int32)
    key = None if ground_id is None else (min(ground_id, sky_id), max(ground_id, sky_id))
    horizon = np.array([key is not None and pc.get(key, 0) >= min_pixels for pc in counts], bool)
    return LeanBatch(
        edges=edge_image(ids),
        faces=np.asarray(face_of_id, bool)[ids].view(np.uint8),
        depth=quantize_depth(rng, depth_far),
        edge_count=edge_count,
        sky_top_fraction=(ids[:, 0, :] == sky_id).mean(axis=1).astype(np.float32),
        horizon=horizon,
    )


def validity(edge_count: np.ndarray, sky_top_fraction: np.ndarray, min_edges: int = MIN_EDGES,
             min_sky_top: float = MIN_SKY_TOP, horizon: np.ndarray | None = None,
             horizon_edge: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """The paper's rules: (valid bool, reason str) per view; ``horizon_edge=False`` leaves the horizon
    (``horizon``: the ground/sky pair was counted) out of the edge count."""
    count = np.asarray(edge_count)
    if not horizon_edge and horizon is not None:
        count = count - np.asarray(horizon, bool)
    few = count < min_edges
    little = np.asarray(sky_top_fraction) < min_sky_top
    reason = np.where(few & little, "few_edges+little_sky",
                      np.where(few, "few_edges", np.where(little, "little_sky", "")))
    return ~(few | little), reason.astype(object)


class JitLean:
    """Lean images in Dr.Jit kernels from :meth:`render.scene.WavefrontTracer.trace` output.

    A lane handles a group of ``G`` = 4 horizontally adjacent pixels (1 where the width is not a multiple
    of 4), read with packet loads; its edges, faces and depth come out packed in pixel order (4 bytes,
    4 bytes, 4 x 16 bits), so the numpy arrays are views, not copies. The edge count runs on the boundary
    adjacencies only, one lane each (about 120,000 of the 9.8 million adjacencies of 256 Berlin views).
    """

    def __init__(self, camera: Camera, sky_id: int, min_pixels: int = MIN_PIXELS,
                 table_bits: int = TABLE_BITS, ground_id: int | None = None) -> None:
        import drjit as dr
        import mitsuba as mi

        self.mi, self.dr = mi, dr
        self.camera = camera
        self.sky_id = int(sky_id)
        self.ground_id = None if ground_id is None else int(ground_id)
        self.n_ids = self.sky_id + 1
        self.min_pixels = int(min_pixels)
        self.table_bits = int(table_bits)
        self.wide = self.n_ids * self.n_ids >= 2**32 - 1  # pair keys need 64 bits
        self.group = 4 if camera.width % 4 == 0 else 1
        self._array4u = getattr(dr, mi.variant().split("_")[0]).ad.Array4u
        self.host = not mi.variant().startswith("cuda")  # arrays live in host memory (numpy views)

    def _load(self, src: Any, index: Any, active: Any = True) -> list[Any]:
        if self.group == 4:
            a = self.dr.gather(self._array4u, src, index, active)
            return [a[0], a[1], a[2], a[3]]
        return [self.dr.gather(self.mi.UInt32, src, index, active)]

    def _adjacency(self, code: Any, g: Any) -> tuple[Any, list[Any], list[tuple[Any, Any, Any]]]:
        """View, codes and the 2G adjacencies (boundary mask, id, neighbour id) of pixel groups ``g``:
        first each pixel's right neighbour, then each pixel's lower one."""
        G, w = self.group, self.camera.width
        p = g * G
        x = p % w
        y = (p // w) % self.camera.height
        view = p // self.camera.pixels
        c = self._load(code, g)
        ids = [v >> 1 for v in c]
        has_next = x + G < w
        nxt = self._load(code, g + 1, has_next)[0] >> 1
        has_below = y < self.camera.height - 1
        below = [v >> 1 for v in self._load(code, g + w // G, has_below)]
        adj = [(ids[k + 1] != ids[k], ids[k], ids[k + 1]) for k in range(G - 1)]
        adj.append((has_next & (nxt != ids[G - 1]), ids[G - 1], nxt))
        adj += [(has_below & (below[k] != ids[k]), ids[k], below[k]) for k in range(G)]
        return view, c, adj

    def _key_slot(self, a: Any, b: Any, view: Any) -> tuple[Any, Any]:
        dr, mi = self.dr, self.mi
        lo, hi = dr.minimum(a, b), dr.maximum(a, b)
        if self.wide:
            key = mi.UInt64(lo) * self.n_ids + mi.UInt64(hi)
            h = mi.UInt32((key * mi.UInt64(0x9E3779B97F4A7C15)) >> (64 - self.table_bits))
        else:
            key = lo * self.n_ids + hi
            h = (key * 2654435761) >> (32 - self.table_bits)
        return key, (view << self.table_bits) + h

    def __call__(self, code: Any, q: Any, n_views: int) -> LeanBatch:
        dr = self.dr
        with dr.scoped_set_flag(dr.JitFlag.ScatterReduceLocal, False):  # 5x faster atomics here
            return self._run(code, q, n_views)

    def _run(self, code: Any, q: Any, n_views: int) -> LeanBatch:
        dr, mi = self.dr, self.mi
        G, w, h = self.group, self.camera.width, self.camera.height
        npix = w * h
        n_groups = n_views * npix // G
        shape = (n_views, h, w)

        # 1) edges, faces and depth, per group of pixels
        g = dr.arange(mi.UInt32, n_groups)
        _, c, adj = self._adjacency(code, g)
        edge = [adj[k][0] | adj[G + k][0] for k in range(G)]
        anyedge = edge[0]
        for e in edge[1:]:
            anyedge = anyedge | e
        if G == 4:
            one = [mi.UInt32(1 << (8 * k)) for k in range(4)]
            edges = (dr.select(edge[0], one[0], 0) | dr.select(edge[1], one[1], 0)
                     | dr.select(edge[2], one[2], 0) | dr.select(edge[3], one[3], 0))
            faces = (c[0] & 1) | ((c[1] & 1) << 8) | ((c[2] & 1) << 16) | ((c[3] & 1) << 24)
            d = self._load(q, g)
            depth = (mi.UInt64(d[0]) | (mi.UInt64(d[1]) << 16) | (mi.UInt64(d[2]) << 32)
                     | (mi.UInt64(d[3]) << 48))
        else:
            edges, faces, depth = edge[0], (c[0] & 1) != 0, q
        dr.eval(edges, faces, depth, anyedge)

        # 2) sky in the top row, per view: few pixels, counted in numpy (on the CPU ``code`` is read in
        # place; from a GPU only the top rows are copied)
        if self.host:
            top = code.numpy().reshape(n_views, npix)[:, :w]
        else:
            t = dr.arange(mi.UInt32, n_views * w)
            top = dr.gather(mi.UInt32, code, (t // w) * npix + t % w).numpy().reshape(n_views, w)
        sky_top = ((top >> 1) == self.sky_id).mean(axis=1, dtype=np.float32)

        # 3) edge count: the boundary adjacencies of the groups with a boundary, one lane each
        edge_count = np.zeros(n_views, np.int32)
        horizon = np.zeros(n_views, bool)
        gi = dr.compress(anyedge)
        if dr.width(gi):
            m, _, _, _ = self._boundary(code, gi, dr.arange(mi.UInt32, dr.width(gi) * 2 * G))
            ai = dr.compress(m)
            _, view, a, b = self._boundary(code, gi, ai)
            key, slot = self._key_slot(a, b, view)
            key_t = mi.UInt64 if self.wide else mi.UInt32
            table = dr.full(key_t, 2**64 - 1 if self.wide else 2**32 - 1, n_views << self.table_bits)
            dr.scatter_reduce(dr.ReduceOp.Min, table, key, slot)
            dr.eval(table, key, slot)  # one kernel: the keys are kept, not recomputed from the ids
            win = dr.gather(key_t, table, slot) == key
            count = dr.zeros(mi.UInt32, n_views << self.table_bits)
            dr.scatter_reduce(dr.ReduceOp.Add, count, 1, slot, win)
            dr.eval(count, win)
            per_view = dr.block_sum(dr.select(count >= self.min_pixels, mi.UInt32(1), mi.UInt32(0)),
                                    1 << self.table_bits)
            edge_count += per_view.numpy().astype(np.int32)
            if self.ground_id is not None:  # the horizon's key, looked up in each view's slot for it
                hkey, hslot = self._horizon_slots(n_views)
                sl = mi.UInt32(hslot.astype(np.uint32))
                hit = ((dr.gather(key_t, table, sl).numpy() == hkey)
                       & (dr.gather(mi.UInt32, count, sl).numpy() >= self.min_pixels))
                horizon |= hit
            lost = ~win.numpy()
            if lost.any():
                self._add_losers(edge_count, ai.numpy()[lost], gi.numpy(), code.numpy(), horizon)

        if G == 4:
            e, f, d = (edges.numpy().view(np.uint8), faces.numpy().view(np.uint8),
                       depth.numpy().view(np.uint16))
        else:
            e, f, d = edges.numpy().view(np.uint8), faces.numpy().view(np.uint8), depth.numpy()
        return LeanBatch(e.reshape(shape), f.reshape(shape), d.reshape(shape), edge_count, sky_top, horizon)

    def _horizon_slots(self, n_views: int) -> tuple[int, np.ndarray]:
        """The ground/sky pair's key and its hash slot in each view's table (as :meth:`_key_slot`)."""
        lo, hi = min(self.ground_id, self.sky_id), max(self.ground_id, self.sky_id)  # type: ignore[type-var]
        key = lo * self.n_ids + hi
        if self.wide:  # unsigned products modulo 2**64 / 2**32, as in the kernel
            h = ((key * 0x9E3779B97F4A7C15) % 2**64) >> (64 - self.table_bits)
        else:
            h = ((key * 2654435761) % 2**32) >> (32 - self.table_bits)
        return key, (np.arange(n_views, dtype=np.int64) << self.table_bits) + h

    def _boundary(self, code: Any, gi: Any, t: Any) -> tuple[Any, Any, Any, Any]:
        """Adjacency ``t`` of the groups ``gi`` (``t = 2G * j + k``: group ``gi[j]``, its pixel ``k`` and
        the right neighbour for ``k < G``, pixel ``k - G`` and the lower one otherwise): (boundary mask,
        view, id, neighbour id)."""
        dr, mi = self.dr, self.mi
        G, w = self.group, self.camera.width
        k = t % (2 * G)
        p = dr.gather(mi.UInt32, gi, t // (2 * G)) * G + k % G
        right = k < G
        inside = dr.select(right, p % w < w - 1, (p // w) % self.camera.height < self.camera.height - 1)
        a = dr.gather(mi.UInt32, code, p) >> 1
        b = dr.gather(mi.UInt32, code, dr.select(right, p + 1, p + w), inside) >> 1
        return inside & (a != b), p // self.camera.pixels, a, b

    def _add_losers(self, edge_count: np.ndarray, lost: np.ndarray, groups: np.ndarray,
                    code: np.ndarray, horizon: np.ndarray | None = None) -> None:
        """Exact counts of the pair keys whose adjacencies ``lost`` (as in :meth:`_boundary`) lost their hash
        slot (few), added in place."""
        G, w = self.group, self.camera.width
        k = lost % (2 * G)
        p = groups[lost // (2 * G)].astype(np.int64) * G + k % G
        nb = np.where(k < G, p + 1, p + w)
        a, b = code[p] >> 1, code[nb] >> 1
        view = p // self.camera.pixels
        keys = np.stack([view, np.minimum(a, b), np.maximum(a, b)], axis=1).astype(np.int64)
        uniq, counts = np.unique(keys, axis=0, return_counts=True)
        np.add.at(edge_count, uniq[counts >= self.min_pixels, 0], 1)
        if horizon is not None and self.ground_id is not None:
            lo, hi = min(self.ground_id, self.sky_id), max(self.ground_id, self.sky_id)
            h = (uniq[:, 1] == lo) & (uniq[:, 2] == hi) & (counts >= self.min_pixels)
            horizon[uniq[h, 0]] = True
