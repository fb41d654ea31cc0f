"""Render and compare: score batches of hypothesis poses against queries' images, inside Dr.Jit.

A query is an ``edges`` and a ``faces`` image (0/1, ``h x w``; from a render, a corrupted render or a
segmentation of a photograph), optionally a ``sky`` mask (the silhouette mode needs it) and an
``unknown`` mask; :meth:`HypothesisScorer.prepare` makes it ready once. A hypothesis is a camera view
(:class:`render.camera.CameraPoses`: position, yaw, pitch, roll and, optionally, its own field of view
and radial distortion); it is traced with the scene's wavefront tracer (facet id and face flag per
pixel) and compared with its query **inside Dr.Jit**, on the traced ids: only a few counts per
hypothesis leave the kernels, never an image. The score (modes ``lean`` and ``silhouette``, the unknown
rule) is defined in :mod:`render.score`, whose numpy functions are its reference.

**Batching.** :meth:`HypothesisScorer.score_many` scores the hypotheses of *several queries* in the same
launches: all hypotheses are laid end to end (queries of one mode, ``exact`` setting and intrinsics kind
together) and cut into launches of up to ``MAX_LANES`` pixels; each view finds its query's per-pixel
word through a per-view slot, so a launch may hold any mix of queries. :meth:`HypothesisScorer.score` is
the one-query case. Results do not depend on what else shares a launch (the counts are integers).

Kernels per launch of ``B`` views: the trace (ids only); one per-pixel kernel for the rendered edges (or
boundaries), faces and the precision and faces counts (block sums per view, two 32-bit counts packed per
64-bit lane); one over the query edge pixels of every view (``B x |Q_e|`` lanes, laid out in numpy and
scatter-added per view and boundary kind) for the recall. No kernel holds a per-query constant, so
each compiles once per scorer and mode (a query's edge count used to be a literal: a compile per query).

Per-pixel query word (uint32): bits 0-1 twice the match weight against the query's edges (silhouette:
its building/sky boundary), bits 2-3 the same against its building/ground boundary, bit 4 the query face,
bit 5 known.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from render.camera import Camera, CameraPoses
from render.scene import as_views
from render.score import (
    MODES,
    ScoreParts,
    combine,
    combine_silhouette,
    downsample_mask,
    downsample_query,
    lean_edges,
    match_weight,
    score_numpy,
    score_silhouette_numpy,
    silhouette_boundaries,
)

__all__ = ["MAX_LANES", "MODES", "HypothesisScorer", "PreparedQuery", "ScoreParts", "camera_inputs",
           "combine", "downsample_mask", "downsample_query", "match_weight", "score_numpy",
           "score_silhouette_numpy"]

MAX_LANES = 1 << 23
"""Pixels per launch (hypotheses x pixels); larger batches are split."""
KNOWN_BIT, FACE_BIT = 5, 4
TYPE_SHIFT = 31


@dataclass(frozen=True)
class PreparedQuery:
    """A query ready to score (see :meth:`HypothesisScorer.prepare`)."""

    mode: str
    exact: bool
    words: np.ndarray  # uint32 (h*w,): the per-pixel query word (module doc)
    lanes: np.ndarray  # uint32 (k,): flat index of each query edge/boundary pixel | kind << 31
    n_q: tuple[int, int]  # query edge pixels (silhouette: sky boundary), building/ground boundary pixels
    edges: np.ndarray  # bool (h, w): the compared query images (after the unknown rule)
    faces: np.ndarray
    sky: np.ndarray | None = None
    unknown: np.ndarray | None = None
    boundaries: tuple[np.ndarray, np.ndarray] | None = None  # silhouette: (building/sky, building/ground)

    @property
    def n_edges(self) -> int:
        """Query edge (or boundary) pixels compared."""
        return len(self.lanes)

    @property
    def masked(self) -> bool:
        return self.unknown is not None


class HypothesisScorer:
    """Scores hypothesis views of one camera (image size; default field of view and distortion) against
    prepared queries on a JIT variant.

    ``scene`` is a :class:`render.scene.CityScene`; views are local AOI coordinates (see
    :meth:`render.camera.CameraPoses.from_array`). On the scalar variant (no Dr.Jit JIT) the batch-sensor
    path renders the ids and the numpy reference scores them.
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
        self.launches = 0  # trace launches so far

    # -- queries ------------------------------------------------------------------------------------------
    def prepare(self, edges: np.ndarray | None, faces: np.ndarray, exact: bool = False, *,
                unknown: np.ndarray | None = None, sky: np.ndarray | None = None,
                mode: str = "lean") -> PreparedQuery:
        """A query of this camera's size ((h, w) images, nonzero = set).

        ``exact``: edges match only on the same pixel (the polish stage's sharper score) instead of within
        1 px (2 px at half weight). ``unknown``: pixels left out of every term. ``mode``: ``lean`` (edges
        and faces) or ``silhouette`` (faces and the building/sky and building/ground boundaries, from
        ``faces`` and ``sky``; ``edges`` is not used and may be None).
        """
        if mode not in MODES:
            raise ValueError(f"score mode {mode!r}: use {' or '.join(MODES)}")
        h, w = self.camera.height, self.camera.width

        def mask(a: np.ndarray | None, what: str) -> np.ndarray | None:
            if a is None:
                return None
            m = np.asarray(a) > 0
            if m.shape != (h, w):
                raise ValueError(f"query {what} {m.shape}, expected ({h}, {w})")
            return m

        f = mask(faces, "faces")
        unk = mask(unknown, "unknown mask")
        if unk is not None and not unk.any():
            unk = None  # nothing unknown: the plain score
        known = np.ones((h, w), bool) if unk is None else ~unk
        s = mask(sky, "sky mask")
        f = f & known
        if mode == "lean":
            e = mask(edges, "edges")
            if e is None:
                raise ValueError("the lean score needs the query's edges")
            e = e & known
            word = match_weight(e, exact).astype(np.uint32)
            lanes = np.flatnonzero(e.ravel()).astype(np.uint32)
            n_q = (len(lanes), 0)
            bounds = None
        else:
            if s is None:
                raise ValueError("the silhouette score needs the query's sky mask")
            if (s & f).any():
                raise ValueError("query sky and faces overlap: a pixel is building or sky, not both")
            sb, gb = silhouette_boundaries(f, s, None if unk is None else known)
            word = (match_weight(sb, exact) | (match_weight(gb, exact) << 2)).astype(np.uint32)
            a, b = np.flatnonzero(sb.ravel()), np.flatnonzero(gb.ravel())
            lanes = np.concatenate([a, b | (1 << TYPE_SHIFT)]).astype(np.uint32)
            n_q = (len(a), len(b))
            e, bounds = sb | gb, (sb, gb)
        word |= f.astype(np.uint32) << FACE_BIT
        word |= known.astype(np.uint32) << KNOWN_BIT
        return PreparedQuery(mode, bool(exact), np.ascontiguousarray(word.ravel()), lanes, n_q, e, f,
                             None if s is None else s & known, unk, bounds)

    # -- scoring ------------------------------------------------------------------------------------------
    def score(self, query: PreparedQuery, views: CameraPoses | np.ndarray,
              rotations: np.ndarray | None = None) -> ScoreParts:
        """Scores of hypothesis views (or, as before, local origins (n, 3) and rotations (n, 3, 3))."""
        return self.score_many([(query, as_views(views, rotations))])[0]

    def score_many(self, items: Sequence[tuple[PreparedQuery, CameraPoses | tuple[np.ndarray, np.ndarray]]]
                   ) -> list[ScoreParts]:
        """Scores of several queries' hypotheses, batched into shared launches (see the module doc):
        ``[(query, views), ...]`` -> one :class:`ScoreParts` per item, in order (``views``: CameraPoses,
        or a pair of origins and rotations). A query may appear in several items."""
        items = [(q, as_views(v) if isinstance(v, CameraPoses) else as_views(*v)) for q, v in items]
        out: list[ScoreParts | None] = [None] * len(items)
        groups: dict[tuple[str, bool, bool], list[int]] = {}
        for i, (q, v) in enumerate(items):
            v.check_lens(self.camera)
            groups.setdefault((q.mode, q.exact, v.per_view_intrinsics), []).append(i)
        for members in groups.values():
            counts = [len(items[i][1]) for i in members]
            views = CameraPoses.concat([items[i][1] for i in members], self.camera)
            slot = np.repeat(np.arange(len(members)), counts)
            queries = [items[i][0] for i in members]
            parts = []
            for lo in range(0, len(views), self.max_views):
                hi = min(lo + self.max_views, len(views))
                parts.append(self._launch(queries, slot[lo:hi], views.take(slice(lo, hi))))
            res = ScoreParts.concat(parts) if parts else None
            start = 0
            for i, c in zip(members, counts, strict=True):
                out[i] = res.take(slice(start, start + c)) if res is not None else _empty(items[i][0].mode)
                start += c
        self.traced += sum(len(v) for _, v in items)
        return out  # type: ignore[return-value]

    def _launch(self, queries: list[PreparedQuery], which: np.ndarray, views: CameraPoses) -> ScoreParts:
        """One launch: views (n) of the queries ``queries[which[i]]``."""
        self.launches += 1
        if not self.jit:
            return self._launch_numpy(queries, which, views)
        used, slot = np.unique(which, return_inverse=True)
        qs = [queries[j] for j in used]
        code = self.tracer.trace_code(views)
        counts = self._count(code, qs, slot.astype(np.uint32), len(views))  # on the whole pool: no resize
        n_q = np.array([q.n_q for q in qs], np.int64)[slot]
        if qs[0].mode == "lean":
            (n_e, tp_p), (inter, union), tp_r = counts
            return combine(n_e, tp_p, n_q[:, 0], tp_r[:, 0], inter, union)
        (n_s, tp_s), (inter, union), tp_r, (n_g, tp_g) = counts
        return combine_silhouette((n_s, tp_s, n_q[:, 0], tp_r[:, 0]), (n_g, tp_g, n_q[:, 1], tp_r[:, 1]),
                                  inter, union)

    def _count(self, code: Any, qs: list[PreparedQuery], slot: np.ndarray, n: int) -> list[Any]:
        """The per-view counts of a traced launch (see the module doc), as numpy arrays."""
        import drjit as dr

        mi = self.mi
        cam = self.camera
        w, h, npix = cam.width, cam.height, cam.pixels
        silhouette = qs[0].mode == "silhouette"
        masked = any(q.masked for q in qs)
        words = mi.UInt32(np.concatenate([q.words for q in qs]) if len(qs) > 1 else qs[0].words)
        slots = mi.UInt32(slot)

        # per pixel: rendered edges (or boundaries), faces; precision and faces counts
        idx = dr.arange(mi.UInt32, n * npix)
        view = idx // npix
        pix = idx - view * npix
        x, y = pix % w, pix // w
        qbase = dr.gather(mi.UInt32, slots, view) * npix + pix
        qw = dr.gather(mi.UInt32, words, qbase)
        c = dr.gather(mi.UInt32, code, idx)
        has_r, has_b = x < w - 1, y < h - 1
        known = mi.Bool(True)
        if masked:
            known = ((qw >> KNOWN_BIT) & 1) == 1
            has_r &= known & (((dr.gather(mi.UInt32, words, qbase + 1, has_r) >> KNOWN_BIT) & 1) == 1)
            has_b &= known & (((dr.gather(mi.UInt32, words, qbase + w, has_b) >> KNOWN_BIT) & 1) == 1)
        right = dr.gather(mi.UInt32, code, idx + 1, has_r)
        below = dr.gather(mi.UInt32, code, idx + w, has_b)
        f = ((c & 1) == 1) & known
        one, zero = mi.UInt64(1), mi.UInt64(0)

        def packed(flag: Any, weight: Any) -> Any:  # (count, weight sum) of a flag in one 64-bit lane
            return dr.select(flag, one, zero) | (mi.UInt64(dr.select(flag, weight, 0)) << 32)

        qf = ((qw >> FACE_BIT) & 1) == 1
        faces = dr.select(f & qf, one, zero) | (dr.select(f | qf, one, zero) << 32)
        if not silhouette:
            e = (has_r & ((right >> 1) != (c >> 1))) | (has_b & ((below >> 1) != (c >> 1)))
            bits = dr.select(e, mi.UInt32(1), mi.UInt32(0))
            sums = [packed(e, qw & 3), faces]
        else:
            sky_code = self.tracer.sky_code

            def pair_sky(a: Any, b: Any) -> Any:  # building/sky in either order
                return (((a & 1) == 1) & (b == sky_code)) | ((a == sky_code) & ((b & 1) == 1))

            def pair_ground(a: Any, b: Any) -> Any:  # building/ground: a face beside neither face nor sky
                ga, gb = ((a & 1) == 0) & (a != sky_code), ((b & 1) == 0) & (b != sky_code)
                return (((a & 1) == 1) & gb) | (ga & ((b & 1) == 1))

            sb = (has_r & pair_sky(c, right)) | (has_b & pair_sky(c, below))
            gb = (has_r & pair_ground(c, right)) | (has_b & pair_ground(c, below))
            bits = dr.select(sb, mi.UInt32(1), mi.UInt32(0)) | dr.select(gb, mi.UInt32(2), mi.UInt32(0))
            sums = [packed(sb, qw & 3), faces, packed(gb, (qw >> 2) & 3)]
        dr.eval(bits, *sums)
        blocks = [dr.block_sum(s, npix) for s in sums]

        # recall: each query edge (boundary) pixel looks for a rendered one of its kind within 2 px
        lane_view = np.repeat(np.arange(n, dtype=np.uint32), np.array([len(q.lanes) for q in qs])[slot])
        rec = dr.zeros(mi.UInt32, 2 * n)
        if len(lane_view):
            lane_word = np.concatenate([qs[s].lanes for s in slot]) if n else np.zeros(0, np.uint32)
            lv, lw = mi.UInt32(lane_view), mi.UInt32(lane_word)
            kind = lw >> TYPE_SHIFT
            p = lw & ((1 << TYPE_SHIFT) - 1)
            px, py = p % w, p // w
            base = lv * npix + p
            near, far = mi.Bool(False), mi.Bool(False)
            reach = 0 if qs[0].exact else 2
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
                    g = ((dr.gather(mi.UInt32, bits, j, ok) >> kind) & 1) == 1
                    if max(abs(dx), abs(dy)) <= 1:
                        near |= g
                    else:
                        far |= g
            weight = dr.select(near, mi.UInt32(2), dr.select(far, mi.UInt32(1), mi.UInt32(0)))
            dr.scatter_reduce(dr.ReduceOp.Add, rec, weight, lv * 2 + kind)
        dr.eval(rec, *blocks)
        lo32 = np.uint64(0xFFFFFFFF)
        out: list[Any] = []
        for b in blocks:
            a = b.numpy()
            out.append(((a & lo32).astype(np.int64), (a >> np.uint64(32)).astype(np.int64)))
        tp_r = rec.numpy().astype(np.int64).reshape(n, 2)
        return [out[0], out[1], tp_r, *out[2:]]

    def _launch_numpy(self, queries: list[PreparedQuery], which: np.ndarray, views: CameraPoses) -> ScoreParts:
        ids = self.trace_ids(views)
        faces = self.scene.face_of_id[ids]
        sky = ids == self.scene.sky_id
        parts = []
        for j in np.unique(which):
            q, rows = queries[j], np.flatnonzero(which == j)
            known = None if q.unknown is None else ~q.unknown
            if q.mode == "lean":
                parts.append((rows, score_numpy(lean_edges(ids[rows], known), faces[rows], q.edges, q.faces,
                                                q.exact, q.unknown)))
            else:
                sb, gb = silhouette_boundaries(faces[rows], sky[rows], known)
                qsb, qgb = q.boundaries  # type: ignore[misc]
                parts.append((rows, score_silhouette_numpy(sb, gb, faces[rows], qsb, qgb, q.faces, q.exact,
                                                           q.unknown)))
        order = np.argsort(np.concatenate([r for r, _ in parts]), kind="stable")
        return ScoreParts.concat([p for _, p in parts]).take(order)

    # -- images -------------------------------------------------------------------------------------------
    def trace_ids(self, views: CameraPoses | np.ndarray, rotations: np.ndarray | None = None) -> np.ndarray:
        """(n, h, w) int64 ids (facets, sky = ``scene.sky_id``) of views (tests and figures)."""
        views = as_views(views, rotations)
        cam = self.camera
        if self.jit:
            code = self.tracer.trace_code(views).numpy().reshape(len(views), cam.height, cam.width)
            return (code >> 1).astype(np.int64)
        b = self.tracer.batch
        return np.concatenate([self.tracer.trace_numpy(views.take(slice(lo, lo + b)))[0]
                               for lo in range(0, len(views), b)])

    def render(self, views: CameraPoses | np.ndarray, rotations: np.ndarray | None = None
               ) -> tuple[np.ndarray, np.ndarray]:
        """Edges and faces (n, h, w) uint8 of views (for figures and tests; copies the images)."""
        from render.lean import edge_image

        ids = self.trace_ids(views, rotations)
        return edge_image(ids), self.scene.face_of_id[ids].astype(np.uint8)

    def render_sky(self, views: CameraPoses | np.ndarray, rotations: np.ndarray | None = None
                   ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Edges, faces and sky (n, h, w) uint8 of views: a rendered query for either score mode."""
        from render.lean import edge_image

        ids = self.trace_ids(views, rotations)
        return (edge_image(ids), self.scene.face_of_id[ids].astype(np.uint8),
                (ids == self.scene.sky_id).astype(np.uint8))


def _empty(mode: str) -> ScoreParts:
    z = np.zeros(0, np.float32)
    return ScoreParts(z, z, z, *((z, z) if mode == "silhouette" else (None, None)))


def camera_inputs(poses: np.ndarray, origin: tuple[float, float], ground: float | np.ndarray = 0.0
                  ) -> tuple[np.ndarray, np.ndarray]:
    """Local origins (n, 3) and rotations (n, 3, 3) of poses (n, 5 or 6): x, y (model CRS), yaw, pitch
    (degrees), camera height above the ground ``ground`` (local z of the ground under each camera) and
    optionally roll. Views with a field of view or distortion of their own: use
    :meth:`render.camera.CameraPoses.from_array`, which this wraps."""
    p = np.asarray(poses, np.float64)
    if p.ndim == 2 and p.shape[1] > 6:
        raise ValueError("camera_inputs returns no per-view field of view; use CameraPoses.from_array")
    v = CameraPoses.from_array(p.reshape(-1, p.shape[-1]) if p.ndim else p, origin, ground)
    return v.origins, v.rotations
