"""Render and compare: score batches of hypothesis poses against one query's lean images.

A query is an ``edges`` and a ``faces`` image (0/1, ``h x w``; from a render, a corrupted render or a
segmentation of a photograph). A hypothesis is a camera pose; it is traced with the scene's wavefront
tracer (:meth:`render.scene.WavefrontTracer.trace_code`: facet id and face flag per pixel) and its edges
and faces are compared with the query's **inside Dr.Jit**, on the traced ids: only four counts per
hypothesis leave the kernels, never an image.

Score of a hypothesis with rendered edges ``E`` and faces ``F`` against the query's ``Q_e`` and ``Q_f``
(edges as in :mod:`render.lean`: an id change to the right or below):

* **edge term**: a distance-tolerant F-score of edge pixels, so a one-pixel shift is not a miss. An edge
  pixel counts as matched with weight 1 when an edge pixel of the other image lies within 1 px
  (chessboard distance: its 3x3 neighbourhood), with weight 1/2 when the nearest lies 2 px away (5x5),
  else 0. ``precision`` = the mean weight of the rendered edge pixels against the query's edges (a weight
  map of the query, precomputed once per query), ``recall`` = the mean weight of the query's edge pixels
  against the rendered edges (each query edge pixel looks up the rendered edges of its 5x5 neighbourhood
  in the kernel), ``F = 2PR / (P + R)`` (0 when either image has no edge pixel). The half weight at 2 px
  gives the score a slope where a hypothesis is close but not yet within a pixel. With ``exact=True``
  (the optional polish stage of :mod:`locate.search`) only the same pixel matches;
* **faces term**: ``IoU = |F ∩ Q_f| / |F ∪ Q_f|`` (1 when both are empty);
* ``score = (F + IoU) / 2``, in [0, 1]; 1 only for a perfect match.

Kernels per launch of ``B`` hypotheses: the trace (ids only), one per-pixel kernel for ``E``, ``F`` and
the precision and faces counts (block sums per hypothesis, two 32-bit counts packed per 64-bit lane), and
one over the ``B x |Q_e|`` query edge pixels for the recall; ``B`` numbers per count leave Dr.Jit.
:func:`score_numpy` is the plain reference of the same score (tests, the scalar variant's path).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from render.camera import Camera, rotations

MAX_LANES = 1 << 23
"""Pixels per launch (hypotheses x pixels); larger batches are split."""


@dataclass
class ScoreParts:
    """Score and its terms per hypothesis."""

    score: np.ndarray
    edge_f: np.ndarray
    faces_iou: np.ndarray


def dilate3(mask: np.ndarray) -> np.ndarray:
    """3x3 (chessboard distance 1) dilation of (..., h, w) boolean images."""
    m = np.asarray(mask, bool)
    p = np.pad(m, [(0, 0)] * (m.ndim - 2) + [(1, 1), (1, 1)])
    h, w = m.shape[-2:]
    out = np.zeros_like(m)
    for dy in range(3):
        for dx in range(3):
            out |= p[..., dy:dy + h, dx:dx + w]
    return out


def combine(n_e: np.ndarray, tp_p: np.ndarray, n_q: int, tp_r: np.ndarray, inter: np.ndarray,
            union: np.ndarray) -> ScoreParts:
    """The score from its counts (see the module doc)."""
    n_e, tp_p, tp_r = (np.asarray(a, np.float64) for a in (n_e, tp_p, tp_r))
    p = np.where(n_e > 0, tp_p / np.maximum(2 * n_e, 1), 0.0)  # matches are counted twice (weights 2 and 1)
    r = tp_r / (2 * n_q) if n_q > 0 else np.zeros_like(p)
    f = np.where(p + r > 0, 2 * p * r / np.maximum(p + r, 1e-12), 0.0)
    union = np.asarray(union, np.float64)
    iou = np.where(union > 0, np.asarray(inter, np.float64) / np.maximum(union, 1), 1.0)
    return ScoreParts(((f + iou) / 2).astype(np.float32), f.astype(np.float32), iou.astype(np.float32))


def match_weight(edges: np.ndarray, exact: bool = False) -> np.ndarray:
    """Twice the match weight of every pixel against edge images (..., h, w): 2 within 1 px of an edge
    pixel (chessboard distance), 1 at 2 px, else 0; ``exact``: 2 on an edge pixel, else 0."""
    if exact:
        return 2 * np.asarray(edges, bool).astype(np.int64)
    d1 = dilate3(edges)
    return d1.astype(np.int64) + dilate3(d1)


def score_numpy(edges: np.ndarray, faces: np.ndarray, q_edges: np.ndarray, q_faces: np.ndarray,
                exact: bool = False) -> ScoreParts:
    """Reference score of rendered (B, h, w) edges/faces against one query's (h, w) images."""
    e, f = np.asarray(edges, bool), np.asarray(faces, bool)
    qe, qf = np.asarray(q_edges, bool), np.asarray(q_faces, bool)
    axes = (-2, -1)
    return combine(e.sum(axes), (e * match_weight(qe, exact)).sum(axes), int(qe.sum()),
                   (qe * match_weight(e, exact)).sum(axes), (f & qf).sum(axes), (f | qf).sum(axes))


def downsample_query(edges: np.ndarray, faces: np.ndarray, factor: int) -> tuple[np.ndarray, np.ndarray]:
    """A query at ``1/factor`` of its size: edges by max-pooling (a line survives), faces by a majority."""
    if factor == 1:
        return np.asarray(edges, np.uint8), np.asarray(faces, np.uint8)
    h, w = edges.shape
    e = np.asarray(edges, bool)[:h - h % factor, :w - w % factor]
    f = np.asarray(faces, np.float32)[:h - h % factor, :w - w % factor]
    e = e.reshape(h // factor, factor, w // factor, factor).any(axis=(1, 3))
    f = f.reshape(h // factor, factor, w // factor, factor).mean(axis=(1, 3)) >= 0.5
    return e.astype(np.uint8), f.astype(np.uint8)


@dataclass
class PreparedQuery:
    """A query's images as Dr.Jit arrays (for :meth:`HypothesisScorer.score`)."""

    weight: Any  # UInt32 (h*w,): twice the match weight against the query's edges (2, 1, 0)
    faces: Any  # Bool (h*w,)
    edge_pixels: Any  # UInt32 (|Q_e|,): flat indices of the query's edge pixels
    n_edges: int
    edges_np: np.ndarray
    faces_np: np.ndarray
    exact: bool = False


class HypothesisScorer:
    """Scores hypothesis poses of one camera against prepared queries on a JIT variant.

    ``scene`` is a :class:`render.scene.CityScene`; poses are local AOI coordinates (see
    :func:`camera_inputs`). On the scalar variant (no Dr.Jit JIT) the batch-sensor path renders the ids and
    :func:`score_numpy` scores them.
    """

    def __init__(self, scene: Any, camera: Camera, depth_far: float = 500.0) -> None:
        import mitsuba as mi

        from render.scene import AovTracer, WavefrontTracer

        self.mi, self.scene, self.camera = mi, scene, camera
        self.jit = not mi.variant().startswith("scalar")
        if self.jit:
            self.tracer = WavefrontTracer(scene, camera, depth_far)
        else:
            self.tracer = AovTracer(scene, camera, batch=16)
        self.max_views = max(1, MAX_LANES // camera.pixels)
        self.traced = 0  # hypotheses traced so far

    def prepare(self, edges: np.ndarray, faces: np.ndarray, exact: bool = False) -> PreparedQuery:
        """A query of this camera's size (uint8/bool (h, w) images); ``exact``: edges match only on the
        same pixel (the polish stage's sharper score) instead of within 1 px (2 px at half weight)."""
        h, w = self.camera.height, self.camera.width
        e, f = np.asarray(edges) > 0, np.asarray(faces) > 0
        if e.shape != (h, w) or f.shape != (h, w):
            raise ValueError(f"query images {e.shape} / {f.shape}, expected ({h}, {w})")
        idx = np.flatnonzero(e.ravel()).astype(np.uint32)
        if not self.jit:
            return PreparedQuery(None, None, None, len(idx), e, f, exact)
        mi = self.mi
        return PreparedQuery(mi.UInt32(match_weight(e, exact).astype(np.uint32).ravel()), mi.Bool(f.ravel()),
                             mi.UInt32(idx), len(idx), e, f, exact)

    def score(self, query: PreparedQuery, origins: np.ndarray, rots: np.ndarray) -> ScoreParts:
        """Scores of hypotheses with local camera origins (n, 3) and rotations (n, 3, 3)."""
        n = len(origins)
        parts = []
        for lo in range(0, n, self.max_views):
            parts.append(self._score(query, origins[lo:lo + self.max_views], rots[lo:lo + self.max_views]))
        self.traced += n
        if len(parts) == 1:
            return parts[0]
        return ScoreParts(*(np.concatenate([getattr(p, k) for p in parts]) for k in ("score", "edge_f",
                                                                                     "faces_iou")))

    def _score(self, query: PreparedQuery, origins: np.ndarray, rots: np.ndarray) -> ScoreParts:
        if not self.jit:
            return self._score_numpy(query, origins, rots)
        import drjit as dr

        mi = self.mi
        cam = self.camera
        w, h, npix = cam.width, cam.height, cam.pixels
        n = len(origins)
        code = self.tracer.trace_code(origins, rots)

        # per pixel: rendered edge and face, precision and faces counts
        idx = dr.arange(mi.UInt32, n * npix)
        pix = idx % npix
        x, y = pix % w, pix // w
        c = dr.gather(mi.UInt32, code, idx)
        a = c >> 1
        has_r, has_b = x < w - 1, y < h - 1
        right = dr.gather(mi.UInt32, code, idx + 1, has_r) >> 1
        below = dr.gather(mi.UInt32, code, idx + w, has_b) >> 1
        e = (has_r & (right != a)) | (has_b & (below != a))
        f = (c & 1) == 1
        qw = dr.gather(mi.UInt32, query.weight, pix)
        qf = dr.gather(mi.Bool, query.faces, pix)
        one, zero = mi.UInt64(1), mi.UInt64(0)
        v1 = dr.select(e, one, zero) | (mi.UInt64(dr.select(e, qw, 0)) << 32)
        v2 = dr.select(f & qf, one, zero) | (dr.select(f | qf, one, zero) << 32)
        dr.eval(e)
        s1 = dr.block_sum(v1, npix)
        s2 = dr.block_sum(v2, npix)
        dr.eval(s1, s2)

        # recall: each query edge pixel looks for a rendered edge in its 3x3 neighbourhood
        k = query.n_edges
        if k:
            lane = dr.arange(mi.UInt32, n * k)
            view = lane // k
            p = dr.gather(mi.UInt32, query.edge_pixels, lane - view * k)
            px, py = p % w, p // w
            base = view * npix + p
            near, far = mi.Bool(False), mi.Bool(False)  # a rendered edge within 1 px, within 2 px
            reach = 0 if query.exact else 2
            for dy in range(-reach, reach + 1):
                for dx in range(-reach, reach + 1):
                    ok = mi.Bool(True)
                    if dx < 0:
                        ok &= px >= -dx
                    if dx > 0:
                        ok &= px < w - dx
                    if dy < 0:
                        ok &= py >= -dy
                    if dy > 0:
                        ok &= py < h - dy
                    off = dy * w + dx
                    j = base + off if off >= 0 else base - (-off)
                    g = dr.gather(mi.Bool, e, j, ok)
                    if max(abs(dx), abs(dy)) <= 1:
                        near |= g
                    else:
                        far |= g
            rec = dr.block_sum(dr.select(near, mi.UInt32(2), dr.select(far, mi.UInt32(1), mi.UInt32(0))), k)
            tp_r = rec.numpy().astype(np.int64)
        else:
            tp_r = np.zeros(n, np.int64)
        a1, a2 = s1.numpy(), s2.numpy()
        mask = np.uint64(0xFFFFFFFF)
        return combine(a1 & mask, a1 >> np.uint64(32), k, tp_r, a2 & mask, a2 >> np.uint64(32))

    def _score_numpy(self, query: PreparedQuery, origins: np.ndarray, rots: np.ndarray) -> ScoreParts:
        from render.lean import edge_image

        ids_parts = []
        for lo in range(0, len(origins), self.tracer.batch):
            ids, _ = self.tracer.trace_numpy(origins[lo:lo + self.tracer.batch], rots[lo:lo + self.tracer.batch])
            ids_parts.append(ids)
        ids = np.concatenate(ids_parts)
        faces = self.scene.face_of_id[ids]
        return score_numpy(edge_image(ids), faces, query.edges_np, query.faces_np, query.exact)

    def render(self, origins: np.ndarray, rots: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Edges and faces (n, h, w) uint8 of hypotheses (for figures and tests; copies the images)."""
        from render.lean import edge_image

        cam = self.camera
        if self.jit:
            code = self.tracer.trace_code(origins, rots).numpy().reshape(len(origins), cam.height, cam.width)
            ids = code >> 1
            return edge_image(ids), (code & 1).astype(np.uint8)
        ids, _ = self.tracer.trace_numpy(origins, rots)
        return edge_image(ids), self.scene.face_of_id[ids].astype(np.uint8)


def camera_inputs(poses: np.ndarray, origin: tuple[float, float], ground: float | np.ndarray = 0.0
                  ) -> tuple[np.ndarray, np.ndarray]:
    """Local origins (n, 3) and rotations (n, 3, 3) of poses (n, 5): x, y (model CRS), yaw, pitch (degrees),
    camera height above the ground ``ground`` (local z of the ground under each camera)."""
    p = np.asarray(poses, np.float64).reshape(-1, 5)
    o = np.stack([p[:, 0] - origin[0], p[:, 1] - origin[1], p[:, 4] + ground], axis=1)
    return o, rotations(p[:, 2], p[:, 3])
