"""The one localizer: from a query and a map's candidates to an answer, the same code for every map.

A map (:class:`MapBackend`: :class:`locate.localizer.Localizer` for an AOI run,
:class:`locate.index.citywide.CityLocalizer` for an index) supplies :class:`locate.candidates.Candidates` and
the render-and-compare search in the scene of each tile. Per query (:func:`locate_query`):

1. **Candidates** of the map for the query and its prior (``retrieve`` of them, best first). With ``coarse``
   (coarse to fine), the first ``coarse`` of them are each scored once at ``1 / coarse_factor`` of the
   query's size (their yaw and ``verify_yaw`` either side) and the best ``candidates`` go on: a place once
   retrieved is scored before it can be dropped.
2. **Verification** (where the map's :class:`LocateConfig` has ``verify``: an index) by render and compare
   at ``1 / verify_factor`` of the query's size, each hypothesis in the scene of its tile: the first
   ``candidates`` (``prior_candidates`` with a prior), each at its yaw and ``verify_yaw`` either side; then
   the ``shortlist`` best distinct places (more than ``distinct_m`` apart, or a turn of more than 45°) on a
   local grid (``local_xy`` m, ``local_yaw`` and ``local_pitch`` degrees either side). The ``refine`` best
   distinct places go on, one search each. Without ``verify`` (an AOI: a network answer and a few
   retrievals) the candidates go on together, as the seeds of one search.
3. **Refinement** (:class:`locate.search.Refiner`, with the query's camera unknowns: ``--height``,
   ``--roll``, ``--fov-range``, its unknown pixels and sky); the answer is the best refined pose.
4. **Confidence** (:mod:`locate.confidence`, the map's calibration for the query's form) and the verdict:
   ``localized`` when the confidence reaches the threshold, never when the answer lies more than
   :data:`PRIOR_SLACK_M` outside the prior's disc, nor when that disc only grazes the map's area (less than
   :data:`locate.priors.GRAZE_SHARE` of it inside); ``reason`` says why not.

The result (:class:`Result`) carries what the prediction row, the single-query JSON, the figure and the
miss accounting need (the candidates and the seeds refined).
"""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass, field
from typing import Any, Protocol

import numpy as np

from locate.candidates import NEAR_M, Candidates
from locate.confidence import FEATURES, Calibration
from locate.priors import GRAZE_SHARE, Prior, disc_share_inside, yaw_gap
from locate.search import POSE_COLUMNS, Answer, Refiner, full_poses
from render.camera import Camera

PRIOR_SLACK_M = 5.0
"""An answer farther than this outside the prior's disc is never ``localized``."""
QUERY_FORMS = ("lean", "corrupted", "labels", "photo", "masks")
"""The query forms (the calibration is keyed by them where the map has one per form)."""


@dataclass
class Query:
    """One query: its masks at ``camera``'s size and what is unknown about its camera.

    ``form``: one of :data:`QUERY_FORMS`. ``unknown`` (pixels left out of the score) and ``sky`` where
    known. ``fov_range``, ``roll``, ``height``: the camera unknowns searched. ``prior``: a prior the query
    brings itself (a photo's EXIF GPS), with ``prior_source``. ``info``: what the JSON states about the
    image (:func:`locate.photo.query.query_info`); ``file``: the :class:`locate.photo.query.FileQuery`.
    """

    edges: np.ndarray
    faces: np.ndarray
    camera: Camera
    form: str = "lean"
    unknown: np.ndarray | None = None
    sky: np.ndarray | None = None
    depth: np.ndarray | None = None
    fov_range: tuple[float, float] | None = None
    roll: bool = False
    height: bool = False
    score: str | None = None
    prior: Prior | None = None
    prior_source: str | None = None
    info: dict[str, Any] = field(default_factory=dict)
    file: Any = None
    name: str | None = None
    extra: dict[str, Any] = field(default_factory=dict)

    def images(self) -> dict[str, np.ndarray]:
        """Channel name -> (h, w) image (what a network input is made of)."""
        out = {"edges": self.edges, "faces": self.faces}
        for k in ("depth", "unknown", "sky"):
            v = getattr(self, k)
            if v is not None:
                out[k] = v
        return out


@dataclass
class LocateConfig:
    """What follows the candidates (see the module doc); ``search`` names the refinement's schedule."""

    retrieve: int = 128
    candidates: int = 48
    prior_candidates: int = 32
    verify: bool = True
    verify_factor: int = 2
    verify_yaw: float = 15.0
    shortlist: int = 6
    local_xy: float = 2.5
    local_yaw: float = 10.0
    local_pitch: float = 3.0
    refine: int = 2
    distinct_m: float = 5.0
    agree_top: int = 10
    search: str = "fast"
    alternatives: int = 3
    coarse: int = 0
    coarse_factor: int = 4

    def as_dict(self) -> dict[str, Any]:
        return asdict(self)


class MapBackend(Protocol):
    """What the localizer needs of a map."""

    locate_config: LocateConfig
    camera_height: float
    step: float

    def candidates(self, query: Query, prior: Prior | None, k: int) -> Candidates: ...

    def candidates_many(self, queries: list[Query], priors: list[Prior | None], k: int) -> list[Candidates]: ...

    def refiner(self, tile: int, query: Query) -> Refiner: ...

    def tile_of(self, x: np.ndarray, y: np.ndarray) -> np.ndarray: ...

    def calibration_for(self, form: str) -> Calibration: ...


@dataclass
class Result:
    """One query's answer (see the module doc): ``pose`` of :data:`locate.search.POSE_COLUMNS` (NaN where
    there is none), the tile of its scene, the confidence features, the verdict and its ``reason``."""

    pose: np.ndarray
    score: float
    tile: int
    features: dict[str, float]
    confidence: float = float("nan")
    localized: bool = False
    reason: str | None = None
    hypotheses: int = 0
    seconds: float = 0.0
    candidates: Candidates = field(default_factory=Candidates.empty)
    refined_from: np.ndarray = field(default_factory=lambda: np.zeros((0, len(POSE_COLUMNS))))
    places: np.ndarray = field(default_factory=lambda: np.zeros((0, 5)))  # verified: x, y, yaw, pitch, score
    alternatives: list[tuple[np.ndarray, float]] = field(default_factory=list)
    network: np.ndarray | None = None  # an AOI network's own answer (x, y, yaw, pitch)
    prior: Prior | None = None
    prior_source: str | None = None
    form: str = "lean"

    @property
    def found(self) -> bool:
        return bool(np.isfinite(self.pose[0]))


def no_answer(reason: str, cands: Candidates, prior: Prior | None, t0: float, form: str,
              network: np.ndarray | None = None) -> Result:
    """The result of a query with no answer: every column present, NaN (the same row width as an answer)."""
    return Result(np.full(len(POSE_COLUMNS), np.nan), float("nan"), -1, {k: 0.0 for k in FEATURES},
                  confidence=0.0, localized=False, reason=reason, seconds=time.perf_counter() - t0,
                  candidates=cands, prior=prior, network=network, form=form)


def search_config(base: str, query: Query, **extra: Any) -> Any:
    """The refinement's schedule for a query: the named preset with the query's camera unknowns."""
    from locate.search import search_preset

    return search_preset(base, height=bool(query.height), roll=bool(query.roll), fov_range=query.fov_range,
                         score=query.score, **extra)


def locate_query(m: MapBackend, query: Query, prior: Prior | None = None, *, prior_source: str | None = None,
                 candidates: Candidates | None = None) -> Result:
    """Locate one query over a map (see the module doc); ``candidates``: the map's, where they were fetched
    for many queries at once (:meth:`MapBackend.candidates_many`)."""
    return locate_many(m, [query], [prior], [prior_source], None if candidates is None else [candidates])[0]


def locate_many(m: MapBackend, queries: list[Query], priors: list[Prior | None],
                sources: list[str | None] | None = None, candidates: list[Candidates] | None = None) -> list[Result]:
    """Locate queries over a map: :func:`locate_query` for each, their verifications scored together (one
    :meth:`render.compare.HypothesisScorer.score_many` call per tile and stage for all of them); each query's
    ``seconds`` holds its own stages and its share of the shared ones."""
    c = m.locate_config
    n = len(queries)
    sources = list(sources) if sources is not None else [None] * n
    t0 = time.perf_counter()
    cands = candidates if candidates is not None else m.candidates_many(queries, priors, c.retrieve)
    shared = time.perf_counter() - t0
    out: list[Result | None] = [None] * n
    todo: list[tuple[int, Candidates, np.ndarray, int]] = []
    for i, (q, p, cs) in enumerate(zip(queries, priors, cands, strict=True)):
        if len(cs) == 0:
            r = no_answer(cs.note or "no candidates", cs, p, time.perf_counter(), q.form, cs.extra.get("network"))
            r.prior_source = sources[i]
            out[i] = r
            continue
        k = c.prior_candidates if p is not None else c.candidates
        fov = q.camera.fov_deg if q.fov_range is None else float(np.mean(q.fov_range))
        n_coarse = 0
        if c.coarse > k and c.verify:
            top, n_coarse = _coarse(m, q, cs.head(c.coarse), k, fov)
        else:
            top = cs.head(k)
        seeds = full_poses(top.poses[:, :4] if top.poses.shape[1] < 5 else top.poses, m.camera_height, fov)
        seeds[:, 6] = np.where(np.isfinite(seeds[:, 6]), seeds[:, 6], fov)
        todo.append((i, top, seeds, n_coarse))
    tv = time.perf_counter()
    if c.verify and todo:
        verified = _verify_many(m, [(queries[i], seeds, top.tile) for i, top, seeds, _ in todo])
    else:
        verified = [([(seeds, int(top.tile[0]))], np.zeros((0, 5)), 0) for _, top, seeds, _ in todo]
    shared += time.perf_counter() - tv
    for (i, _, _, n_coarse), (groups, places, n_hyp) in zip(todo, verified, strict=True):
        out[i] = _refine(m, queries[i], priors[i], sources[i], cands[i], groups, places, n_hyp + n_coarse)
    for r in out:
        r.seconds += shared / max(1, n)  # type: ignore[union-attr]
    return out  # type: ignore[return-value]


def _refine(m: MapBackend, query: Query, prior: Prior | None, prior_source: str | None, cands: Candidates,
            groups: list[tuple[np.ndarray, int]], places: np.ndarray, n_hyp: int) -> Result:
    """Refinement of the seed groups, the confidence and the verdict (see the module doc)."""
    t0 = time.perf_counter()
    c = m.locate_config
    network = cands.extra.get("network")
    refined: list[tuple[Answer, int]] = []
    for g, t in groups:
        ans = m.refiner(t, query).localize(query.edges, query.faces, g, unknown=query.unknown, sky=query.sky)
        n_hyp += ans.hypotheses
        refined.append((ans, t))
    scores = np.array([a.score if np.isfinite(a.score) else -np.inf for a, _ in refined])
    best = int(np.argmax(scores))
    answer, tile = refined[best]
    if not np.isfinite(answer.pose[0]):
        r = no_answer("no finite seed", cands, prior, t0, query.form, network)
        r.prior_source = prior_source
        return r
    others = [a.score for i, (a, _) in enumerate(refined) if i != best
              and np.hypot(*(a.pose[:2] - answer.pose[:2])) > c.distinct_m]
    feats = _features(m, answer, others, cands, places, best if c.verify else None)
    cal = m.calibration_for(query.form)
    out = Result(answer.pose.copy(), float(answer.score), tile, feats, hypotheses=n_hyp, candidates=cands,
                 refined_from=np.concatenate([g for g, _ in groups]), places=places, network=network, prior=prior,
                 prior_source=prior_source, form=query.form)
    out.alternatives = _alternatives(refined, best, places, c)
    if np.isfinite(answer.score):
        out.confidence = float(cal.confidence(feats))
        out.localized = bool(cal.localized(out.confidence))
        if not out.localized:
            out.reason = f"low confidence ({out.confidence:.2f} < {cal.threshold:.2f})"
    else:
        out.confidence, out.reason = float("nan"), "not refined (--refine none): the network's answer alone"
    if prior is not None:
        off = float(np.hypot(answer.pose[0] - prior.x, answer.pose[1] - prior.y)) - prior.radius_m
        share = disc_share_inside(prior, m.area_bbox) if getattr(m, "area_bbox", None) is not None else 1.0
        if off > PRIOR_SLACK_M:
            out.localized = False
            out.reason = f"the answer lies {off:.1f} m outside the prior's disc"
        elif share < GRAZE_SHARE:
            out.localized = False
            out.reason = f"the prior's disc only grazes the map's area ({100 * share:.0f} % of it inside)"
    out.seconds = time.perf_counter() - t0
    return out


def _coarse(m: MapBackend, query: Query, cands: Candidates, k: int, fov: float) -> tuple[Candidates, int]:
    """Coarse-to-fine: every one of the first ``coarse`` candidates scored once at ``1 / coarse_factor`` of the
    query's size (the largest factor up to it that divides the size and leaves 8 pixels a side), at its own
    yaw and ``verify_yaw`` either side; the ``k`` best go on to verification, best first.
    Nothing retrieved is dropped unscored."""
    c = m.locate_config
    w, h = query.camera.width, query.camera.height
    fc = max([f for f in range(1, c.coarse_factor + 1) if w % f == 0 and h % f == 0 and min(w, h) // f >= 8] or [1])
    seeds = full_poses(cands.poses[:, :4] if cands.poses.shape[1] < 5 else cands.poses, m.camera_height, fov)
    seeds[:, 6] = np.where(np.isfinite(seeds[:, 6]), seeds[:, 6], fov)
    first = m.refiner(int(cands.tile[0]), query)
    prepared = first.prepare(fc, query.edges, query.faces, query.unknown, query.sky, first.score_mode(query.sky))
    turns = np.array([0.0, -c.verify_yaw, c.verify_yaw])
    hyp = np.repeat(seeds, len(turns), axis=0)
    hyp[:, 2] += np.tile(turns, len(seeds))
    tiles = np.repeat(cands.tile, len(turns))
    s = np.zeros(len(hyp), np.float32)
    for tt in np.unique(tiles):
        sel = np.flatnonzero(tiles == tt)
        ref = m.refiner(int(tt), query)
        s[sel] = ref.score(fc, prepared, ref._clip(hyp[sel].copy()))
    s = s.reshape(len(seeds), len(turns))
    keep = np.argsort(-s.max(axis=1), kind="stable")[:k]
    poses = hyp.reshape(len(seeds), len(turns), -1)[keep, s[keep].argmax(axis=1)][:, :cands.poses.shape[1]]
    out = Candidates(poses, s[keep].max(axis=1), cands.source[keep], cands.tile[keep], cands.note, cands.extra)
    return out, len(hyp)


def _score_batch(m: MapBackend, factor: int, jobs: list[tuple[Query, Any, np.ndarray, np.ndarray]]
                 ) -> list[np.ndarray]:
    """Scores of each job's hypotheses (``(query, prepared query, hypotheses (n, 7), tiles (n,))``), each in
    its tile's scene: one ``score_many`` call per tile and camera for all the jobs."""
    from render.camera import CameraPoses

    out = [np.zeros(len(h), np.float32) for _, _, h, _ in jobs]
    groups: dict[tuple[int, int, int, float], tuple[Refiner, list[tuple[int, np.ndarray, Any, Any]]]] = {}
    for j, (q, prepared, hyp, tiles) in enumerate(jobs):
        for t in np.unique(tiles):
            sel = np.flatnonzero(tiles == t)
            ref = m.refiner(int(t), q)
            h = ref._clip(hyp[sel].copy())
            k = 7 if ref.config.fov_range is not None else 6 if ref.config.roll else 5  # as Refiner.score
            views = CameraPoses.from_array(h[:, :k], ref.bundle.origin, ref.ground(h[:, 0], h[:, 1]))
            key = (int(t), q.camera.width, q.camera.height, float(q.camera.fov_deg))
            groups.setdefault(key, (ref, []))[1].append((j, sel, prepared, views))
    for ref, members in groups.values():
        res = ref.scorer(factor).score_many([(p, v) for _, _, p, v in members])
        for (j, sel, _, _), r in zip(members, res, strict=True):
            out[j][sel] = r.score
    return out


def _verify_many(m: MapBackend, items: list[tuple[Query, np.ndarray, np.ndarray]]
                 ) -> list[tuple[list[tuple[np.ndarray, int]], np.ndarray, int]]:
    """Verification (see the module doc) of several queries at once, ``(query, seeds (n, 7), tiles (n,))``
    each: per query the seed groups to refine (one place each), the verified places (x, y, yaw, pitch,
    score) and the hypotheses scored."""
    c = m.locate_config
    fv = c.verify_factor
    prepared = []
    for q, _, tiles in items:
        first = m.refiner(int(tiles[0]), q)
        prepared.append(first.prepare(fv, q.edges, q.faces, q.unknown, q.sky, first.score_mode(q.sky)))
    turns = np.array([0.0, -c.verify_yaw, c.verify_yaw])
    jobs = []
    for (q, seeds, tiles), p in zip(items, prepared, strict=True):
        hyp = np.repeat(seeds, len(turns), axis=0)
        hyp[:, 2] += np.tile(turns, len(seeds))
        jobs.append((q, p, hyp, np.repeat(tiles, len(turns))))
    s1 = _score_batch(m, fv, jobs)
    off = _local_grid(c)
    jobs2, shorts = [], []
    for (q, seeds, tiles), p, s in zip(items, prepared, s1, strict=True):
        s = s.reshape(len(seeds), len(turns))
        places = seeds.copy()
        places[:, 2] += turns[s.argmax(axis=1)]
        short = distinct(places, s.max(axis=1), c.shortlist, c.distinct_m)
        hyp = (places[short][:, None, :] + off[None]).reshape(-1, len(POSE_COLUMNS))
        t2 = np.repeat(tiles[short], len(off))
        t2 = np.where((tt := m.tile_of(hyp[:, 0], hyp[:, 1])) >= 0, tt, t2)
        jobs2.append((q, p, hyp, t2))
        shorts.append(short)
    s2 = _score_batch(m, fv, jobs2)
    out = []
    for (_, seeds, _), (_, _, hyp, t2), short, sc in zip(items, jobs2, shorts, s2, strict=True):
        sc = sc.reshape(len(short), len(off))
        j = sc.argmax(axis=1)
        v2 = sc[np.arange(len(short)), j]
        best = hyp.reshape(len(short), len(off), -1)[np.arange(len(short)), j]
        bt = t2.reshape(len(short), len(off))[np.arange(len(short)), j]
        order = np.argsort(-v2, kind="stable")
        best, v2, bt = best[order], v2[order], bt[order]
        pick = distinct(best, v2, c.refine, c.distinct_m)
        n_hyp = len(seeds) * len(turns) + len(hyp)
        out.append(([(best[p:p + 1], int(bt[p])) for p in pick], np.column_stack([best[:, :4], v2]), n_hyp))
    return out


def _features(m: MapBackend, answer: Answer, others: list[float], cands: Candidates, places: np.ndarray,
              own: int | None) -> dict[str, float]:
    """The confidence features of an answer (see :mod:`locate.confidence`); ``own``: the verified place it
    was refined from (None without verification)."""
    c = m.locate_config
    if own is not None and len(places):
        seed = places[own]
        far = np.hypot(places[:, 0] - seed[0], places[:, 1] - seed[1]) > c.distinct_m
        verify_margin = float(seed[4] - (places[far, 4].max() if far.any() else 0.0))
    else:
        verify_margin = 0.0
    p = answer.pose
    top = cands.poses[:c.agree_top]
    reach = max(c.distinct_m, m.step)
    agree = float(np.mean(np.hypot(top[:, 0] - p[0], top[:, 1] - p[1]) <= reach)) if len(top) else 0.0
    margin = float(answer.score - max(others)) if others else verify_margin
    return {"score": float(answer.score), "margin": margin, "verify_margin": verify_margin, "agreement": agree}


def _alternatives(refined: list[tuple[Answer, int]], best: int, places: np.ndarray, c: LocateConfig
                  ) -> list[tuple[np.ndarray, float]]:
    """The best distinct other answers: other refined places, then verified places, more than ``distinct_m``
    from the answer and from each other."""
    ans = refined[best][0].pose
    pool = [(a.pose[:4], float(a.score)) for i, (a, _) in enumerate(refined) if i != best and np.isfinite(a.score)]
    pool += [(p[:4], float(p[4])) for p in places]
    out: list[tuple[np.ndarray, float]] = []
    for pose, s in sorted(pool, key=lambda t: -t[1]):
        if all(np.hypot(*(pose[:2] - q[:2])) > c.distinct_m for q in [ans[:2], *[o[0][:2] for o in out]]):
            out.append((np.asarray(pose, float), s))
        if len(out) >= c.alternatives:
            break
    return out


def _local_grid(c: LocateConfig) -> np.ndarray:
    """Offsets (n, 7) of the second verification around a place."""
    xy = np.array([-c.local_xy, 0.0, c.local_xy])
    yaw = np.array([-c.local_yaw, 0.0, c.local_yaw])
    pitch = np.array([-c.local_pitch, 0.0, c.local_pitch])
    g = np.meshgrid(xy, xy, yaw, pitch, [0.0], [0.0], [0.0], indexing="ij")
    return np.stack([a.ravel() for a in g], axis=1)


def distinct(poses: np.ndarray, scores: np.ndarray, k: int, dist: float) -> np.ndarray:
    """Rows of the ``k`` best poses that are more than ``dist`` metres or 45° apart, best first."""
    chosen: list[int] = []
    for i in np.argsort(-scores, kind="stable"):
        if all(np.hypot(*(poses[i, :2] - poses[j, :2])) > dist or yaw_gap(poses[i, 2], poses[j, 2]) > 45.0
               for j in chosen):
            chosen.append(int(i))
        if len(chosen) == k:
            break
    return np.asarray(chosen, np.int64)


def miss_stage(result: Result, x: float, y: float, near_m: float = NEAR_M) -> str | None:
    """Which stage lost a query that ended more than ``near_m`` off its truth: ``not_in_candidates``,
    ``cut_before_refinement`` or ``refined_wrong`` (None: not a miss)."""
    from locate.candidates import truth_rank

    if result.found and np.hypot(result.pose[0] - x, result.pose[1] - y) < near_m:
        return None
    if truth_rank(result.candidates.poses, x, y, near_m) is None:
        return "not_in_candidates"
    if truth_rank(result.refined_from, x, y, near_m) is None:
        return "cut_before_refinement"
    return "refined_wrong"
