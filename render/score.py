"""The render-and-compare score: its definition, in plain numpy (the reference of :mod:`render.compare`).

A hypothesis' rendered images are compared with one query's. Two modes (``MODES``):

* **lean** (the default): the edges (as in :mod:`render.lean`: an id change to the right or below) and
  the faces. **Edge term**: a distance-tolerant F-score of edge pixels, so a one-pixel shift is not a
  miss. An edge pixel counts as matched with weight 1 when an edge pixel of the other image lies within
  1 px (chessboard distance: its 3x3 neighbourhood), with weight 1/2 when the nearest lies 2 px away
  (5x5), else 0. ``precision`` = the mean weight of the rendered edge pixels against the query's edges,
  ``recall`` = the mean weight of the query's edge pixels against the rendered edges, ``F = 2PR / (P +
  R)`` (0 when either image has no edge pixel). The half weight at 2 px gives the score a slope where a
  hypothesis is close but not yet within a pixel. With ``exact`` (the optional polish stage of
  :mod:`locate.search`) only the same pixel matches. **Faces
  term**: ``IoU = |F ∩ Q_f| / |F ∪ Q_f|`` (1 when both are empty). ``score = (F + IoU) / 2``, in [0, 1];
  1 only for a perfect match.
* **silhouette**: only what a semantic segmentation gives reliably. Every pixel is *building* (a face),
  *sky* or *ground* (neither). Two boundaries, each drawn on the left/top pixel of a horizontally or
  vertically adjacent pair like the edges: the **building/sky** boundary (a building pixel beside a sky
  pixel) and the **building/ground** boundary. Facet edges between facades, roof lines inside the
  building region and the horizon (ground/sky) are not used. Each boundary gets the edge term's
  distance-tolerant F-score against the same boundary of the query (a sky-boundary pixel matches only
  sky-boundary pixels), except that two images without that boundary agree (F = 1; a boundary in one
  image only gives 0). ``edge_f = (F_sky + F_ground) / 2``, ``score = (edge_f + IoU) / 2``.

**Unknown pixels** (an optional per-query mask: trees, cars, people of a label map, occluders) are left
out of every term: an edge or boundary pixel is one whose right or lower neighbour differs *and both
pixels are known*, every count (edge pixels, matches, faces) runs over known pixels only, and the query's
own edges are cleared where unknown. Without a mask (or with no unknown pixel) the score is the one
above.

:func:`score_numpy` (lean) and :func:`score_silhouette_numpy` are the plain references; :func:`lean_edges`
and :func:`silhouette_boundaries` make the images they compare, with the unknown rule.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

MODES = ("lean", "silhouette")


@dataclass
class ScoreParts:
    """Score and its terms per hypothesis (``sky_f`` / ``ground_f``: the silhouette mode's boundaries)."""

    score: np.ndarray
    edge_f: np.ndarray
    faces_iou: np.ndarray
    sky_f: np.ndarray | None = None
    ground_f: np.ndarray | None = None

    @staticmethod
    def concat(parts: list[ScoreParts]) -> ScoreParts:
        if len(parts) == 1:
            return parts[0]
        opt = {k: (None if any(getattr(p, k) is None for p in parts)
                   else np.concatenate([getattr(p, k) for p in parts]))
               for k in ("sky_f", "ground_f")}
        return ScoreParts(*(np.concatenate([getattr(p, k) for p in parts]) for k in ("score", "edge_f", "faces_iou")),
                          **opt)

    def take(self, index: slice | np.ndarray) -> ScoreParts:
        return ScoreParts(self.score[index], self.edge_f[index], self.faces_iou[index],
                          None if self.sky_f is None else self.sky_f[index],
                          None if self.ground_f is None else self.ground_f[index])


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


def match_weight(edges: np.ndarray, exact: bool = False) -> np.ndarray:
    """Twice the match weight of every pixel against edge images (..., h, w): 2 within 1 px of an edge
    pixel (chessboard distance), 1 at 2 px, else 0; ``exact``: 2 on an edge pixel, else 0."""
    if exact:
        return 2 * np.asarray(edges, bool).astype(np.int64)
    d1 = dilate3(edges)
    return d1.astype(np.int64) + dilate3(d1)


def f_score(n_e: np.ndarray, tp_p: np.ndarray, n_q: np.ndarray | int, tp_r: np.ndarray,
            both_empty: float = 0.0) -> np.ndarray:
    """The distance-tolerant F-score from its counts: rendered edge pixels ``n_e`` and twice their summed
    match weight ``tp_p``, query edge pixels ``n_q`` and twice theirs ``tp_r``; ``both_empty`` where
    neither image has an edge pixel (0 where only one has)."""
    n_e, tp_p, tp_r = (np.asarray(a, np.float64) for a in (n_e, tp_p, tp_r))
    n_q = np.broadcast_to(np.asarray(n_q, np.float64), n_e.shape)
    p = np.where(n_e > 0, tp_p / np.maximum(2 * n_e, 1), 0.0)  # matches are counted twice (weights 2 and 1)
    r = np.where(n_q > 0, tp_r / np.maximum(2 * n_q, 1), 0.0)
    f = np.where(p + r > 0, 2 * p * r / np.maximum(p + r, 1e-12), 0.0)
    return np.where((n_e == 0) & (n_q == 0), both_empty, f)


def iou(inter: np.ndarray, union: np.ndarray) -> np.ndarray:
    """Faces IoU from its counts (1 when both images are empty)."""
    union = np.asarray(union, np.float64)
    return np.where(union > 0, np.asarray(inter, np.float64) / np.maximum(union, 1), 1.0)


def combine(n_e: np.ndarray, tp_p: np.ndarray, n_q: np.ndarray | int, tp_r: np.ndarray, inter: np.ndarray,
            union: np.ndarray) -> ScoreParts:
    """The lean score from its counts (see the module doc)."""
    f, u = f_score(n_e, tp_p, n_q, tp_r), iou(inter, union)
    return ScoreParts(((f + u) / 2).astype(np.float32), f.astype(np.float32), u.astype(np.float32))


def combine_silhouette(sky: tuple[np.ndarray, ...], ground: tuple[np.ndarray, ...], inter: np.ndarray,
                       union: np.ndarray) -> ScoreParts:
    """The silhouette score from the counts ``(n_e, tp_p, n_q, tp_r)`` of either boundary and the faces."""
    fs, fg = f_score(*sky, both_empty=1.0), f_score(*ground, both_empty=1.0)
    e, u = (fs + fg) / 2, iou(inter, union)
    return ScoreParts(((e + u) / 2).astype(np.float32), e.astype(np.float32), u.astype(np.float32),
                      fs.astype(np.float32), fg.astype(np.float32))


def _pairs(a: np.ndarray, b: np.ndarray, known: np.ndarray | None, differ: object) -> np.ndarray:
    """Pixels whose right or lower neighbour forms a pair (``differ(x, y)`` on (values at p, at neighbour)),
    both pixels known."""
    out = np.zeros(np.broadcast_shapes(np.shape(a)), bool)
    pairs = ((np.s_[..., :, :-1], np.s_[..., :, 1:]), (np.s_[..., :-1, :], np.s_[..., 1:, :]))
    for here, there in pairs:
        hit = differ(a[here], b[there])  # type: ignore[operator]
        if known is not None:
            hit = hit & known[here] & known[there]
        out[here] |= hit
    return out


def lean_edges(ids: np.ndarray, known: np.ndarray | None = None) -> np.ndarray:
    """(..., h, w) bool edges of ids: an id change to the right or below, both pixels known (``known``:
    (h, w) or broadcastable; None: all)."""
    ids = np.asarray(ids)
    k = None if known is None else np.broadcast_to(np.asarray(known, bool), ids.shape)
    return _pairs(ids, ids, k, np.not_equal)


def silhouette_boundaries(faces: np.ndarray, sky: np.ndarray, known: np.ndarray | None = None
                          ) -> tuple[np.ndarray, np.ndarray]:
    """(building/sky, building/ground) boundary images (..., h, w) of building (``faces``) and ``sky``
    masks; ground is neither; pairs with an unknown pixel do not count."""
    f = np.asarray(faces, bool)
    s = np.asarray(sky, bool) & ~f
    cls = np.where(f, 1, np.where(s, 2, 0)).astype(np.int8)  # ground 0, building 1, sky 2
    k = None if known is None else np.broadcast_to(np.asarray(known, bool), cls.shape)
    sky_b = _pairs(cls, cls, k, lambda x, y: (x + y == 3) & (x != y))
    ground_b = _pairs(cls, cls, k, lambda x, y: (x + y == 1) & (x != y))
    return sky_b, ground_b


def _counts(edges: np.ndarray, q_edges: np.ndarray, exact: bool) -> tuple[np.ndarray, ...]:
    axes = (-2, -1)
    return (edges.sum(axes), (edges * match_weight(q_edges, exact)).sum(axes), int(q_edges.sum()),
            (q_edges * match_weight(edges, exact)).sum(axes))


def score_numpy(edges: np.ndarray, faces: np.ndarray, q_edges: np.ndarray, q_faces: np.ndarray,
                exact: bool = False, unknown: np.ndarray | None = None) -> ScoreParts:
    """Reference lean score of rendered (B, h, w) edges/faces against one query's (h, w) images; with
    ``unknown`` (h, w) the rendered edges must follow its rule (:func:`lean_edges` with ``known``)."""
    k = np.ones(np.shape(q_faces), bool) if unknown is None else ~np.asarray(unknown, bool)
    e, f = np.asarray(edges, bool) & k, np.asarray(faces, bool) & k
    qe, qf = np.asarray(q_edges, bool) & k, np.asarray(q_faces, bool) & k
    axes = (-2, -1)
    return combine(*_counts(e, qe, exact), (f & qf).sum(axes), (f | qf).sum(axes))


def score_silhouette_numpy(sky_b: np.ndarray, ground_b: np.ndarray, faces: np.ndarray, q_sky_b: np.ndarray,
                           q_ground_b: np.ndarray, q_faces: np.ndarray, exact: bool = False,
                           unknown: np.ndarray | None = None) -> ScoreParts:
    """Reference silhouette score of rendered (B, h, w) boundaries and faces against one query's (h, w)
    (boundaries from :func:`silhouette_boundaries`, with the same ``known`` on both sides)."""
    k = np.ones(np.shape(q_faces), bool) if unknown is None else ~np.asarray(unknown, bool)
    f, qf = np.asarray(faces, bool) & k, np.asarray(q_faces, bool) & k
    sky = _counts(np.asarray(sky_b, bool) & k, np.asarray(q_sky_b, bool) & k, exact)
    ground = _counts(np.asarray(ground_b, bool) & k, np.asarray(q_ground_b, bool) & k, exact)
    axes = (-2, -1)
    return combine_silhouette(sky, ground, (f & qf).sum(axes), (f | qf).sum(axes))


def downsample_mask(mask: np.ndarray, factor: int, rule: str = "majority") -> np.ndarray:
    """An (h, w) mask at ``1/factor`` of its size (uint8): ``any`` keeps a pixel set where any of its block
    is (edges: a line survives), ``majority`` where at least half is."""
    m = np.asarray(mask)
    if factor == 1:
        return (m > 0).astype(np.uint8)
    h, w = m.shape
    block = (m[:h - h % factor, :w - w % factor] > 0).reshape(h // factor, factor, w // factor, factor)
    if rule == "any":
        return block.any(axis=(1, 3)).astype(np.uint8)
    if rule == "majority":
        return (block.mean(axis=(1, 3)) >= 0.5).astype(np.uint8)
    raise ValueError(f"downsample rule {rule!r}: use any or majority")


def downsample_query(edges: np.ndarray, faces: np.ndarray, factor: int) -> tuple[np.ndarray, np.ndarray]:
    """A query at ``1/factor`` of its size: edges by max-pooling (a line survives), faces by a majority
    (sky and unknown masks: :func:`downsample_mask` with ``majority``)."""
    return downsample_mask(edges, factor, "any"), downsample_mask(faces, factor, "majority")
