"""The render-and-compare search: refine seed poses of one query in one AOI, independent of any network.

A query is a view's lean images (edges and faces), from any pose: off the grid, at another camera height
or field of view, corrupted (:mod:`render.corrupt`), or a photo's segmentation. The seeds (x, y, yaw,
pitch[, z]) come from elsewhere (:mod:`locate.localizer`: the network's answer and retrieval); a seed
without a height starts at the grid's camera height. The schedule (:class:`SearchConfig`):

1. **Coarse stage** (images at ``1 / coarse_factor`` of the query's size, the query downsampled by
   :func:`render.compare.downsample_query`): around every seed a grid of ``±coarse_xy`` m at
   ``coarse_xy_step``, ``±coarse_yaw``° at ``coarse_yaw_step`` and the pitch offsets ``coarse_pitch``
   (pitch clipped to the grid's range widened by 3°). The ``keep`` best hypotheses that are at least
   1.5 m or 7.5° apart go on.
2. **Local refinement** (pattern search): per candidate 20 moves (±s on each of x, y, yaw, pitch, the
   four xy diagonals, and x or y combined with a turn), ``random_moves`` random directions, two momentum
   moves (the last successful displacement, once and twice) and a line search along the gradient of a
   linear fit to the neighbours' scores; plus ``±s_z`` on the camera height when ``height`` is on. A
   candidate moves to its best hypothesis when that scores higher and its steps grow by ``grow``, else
   they shrink by ``shrink``. ``rounds_coarse`` rounds run at the coarse size, then ``rounds`` at the
   query's size (only the best candidate after ``prune_after`` of them).
3. **CMA stage**: ``cma_generations`` generations of ``cma_lambda`` samples from a Gaussian around the
   best candidate (initial standard deviations ``cma_sigma``) whose mean and covariance follow the best
   quarter of each generation (a rank-mu update). It learns the ridges of the score (a sideways step and
   a turn change a view alike), where the axis-aligned search stalls: from poses perturbed by about 2 m,
   5° and 2°, the share refined to within 1 m went from 0.77 to 0.93 (30 clean demo queries).

**Camera unknowns.** A hypothesis has the seven columns of :data:`POSE_COLUMNS`: x, y, yaw, pitch, the
camera height z, roll and the horizontal field of view. Only the searched ones move: z with ``height``
(within ``height_range`` of the grid's camera height), roll with ``roll`` (within ±``roll_limit``, 10°;
the coarse stage tries ``coarse_roll``) and the field of view with ``fov_range`` (the coarse stage tries
``coarse_fov`` values spread over the range; otherwise the query camera's). Each searched column gets its
own pattern moves, step (``step_z``, ``step_roll``, ``step_fov``) and CMA deviation
(``cma_sigma_extra``); the line search fits the gradient over the searched columns only. From a view
rendered with roll 4° and a 68° field of view and a seed 1.4 m and 3° off, the answer's roll and field of
view came within 0.3° and 1° (``tests/test_photo_search.py``).

**Sweep** (``global_step`` > 0, the ``wide`` preset): where the network's answer is weak (a photo's label
map: the network never saw a view without facet edges), positions every ``global_step`` m over the AOI's
free space, yaw every ``global_yaw_step``° and three fields of view across a searched range are scored at
``1 / global_factor`` of the query's size, and the ``global_keep`` best distinct hypotheses join the seeds.

:data:`SEARCH_PRESETS` names the schedules: ``default`` (the one above), ``fast`` (2 retrieval seeds,
one coarse pitch, 2 candidates and fewer rounds and generations: about a third of the hypotheses) and
``wide`` (the default plus the sweep).

Every hypothesis is scored by :class:`render.compare.HypothesisScorer` (inside Dr.Jit), rendered with the
query's camera and the hypothesis' own roll and field of view, in one of two modes (``score``): ``lean``
((edge F-score within 1 px + faces IoU) / 2) or ``silhouette`` (faces IoU and the building/sky and
building/ground boundaries: what a label map gives); by default silhouette where the query knows its sky
(a label map), lean otherwise. A query's unknown pixels (trees, cars, padding) are left out of every term.
The answer is the best-scoring hypothesis seen.

Size: one search, its schedule and its stages (coarse grid, sweep, pattern search, CMA) share the
hypothesis layout and the clipping rules; split, they would pass both back and forth.
"""

from __future__ import annotations

import copy
import time
from dataclasses import asdict, dataclass, field, replace
from typing import Any

import numpy as np

from citygeo.angles import angle_diff_deg
from citygeo.bundle import Bundle
from citygeo.errors import CityGeoError
from citygeo.queries import ground_height
from citygeo.settings import camera_height_of
from render.camera import Camera, CameraPoses
from render.compare import HypothesisScorer, PreparedQuery
from render.scene import CityScene
from render.score import downsample_mask, downsample_query
from render.variant import setup_variant

REFINE = ("none", "local")
"""``citygeo locate --refine``: ``local`` searches around the seeds, ``none`` keeps the first seed."""


@dataclass
class SearchConfig:
    """The search schedule (see the module doc)."""

    seeds: int = 4  # retrieval seeds besides the network's answer
    coarse_factor: int = 2
    coarse_xy: float = 4.0
    coarse_xy_step: float = 2.0
    coarse_yaw: float = 10.0
    coarse_yaw_step: float = 5.0
    coarse_pitch: tuple[float, ...] = (-3.0, 0.0, 3.0)
    keep: int = 3
    rounds_coarse: int = 6
    rounds: int = 2
    prune_after: int = 2
    min_step_xy: float = 0.04
    random_moves: int = 8
    polish_rounds: int = 0
    cma_generations: int = 12  # a CMA-style search after the pattern search (0: none)
    cma_lambda: int = 24
    cma_rate: float = 0.5
    cma_sigma: tuple[float, float, float] = (1.0, 2.0, 1.0)  # x/y (m), yaw, pitch (degrees)
    random_reach: float = 1.0  # random moves reach up to this many steps
    grow: float = 1.5  # step factor after a move that improved the score
    shrink: float = 0.5  # after one that did not
    line_steps: tuple[float, ...] = (0.5, 1.0, 2.0, 4.0, 8.0)  # along the fitted gradient, in steps
    step_xy: float = 1.0
    step_yaw: float = 2.5
    step_pitch: float = 1.5
    height: bool = False
    step_z: float = 0.2
    height_range: tuple[float, float] = (-0.8, 0.8)  # around the grid's camera height
    score: str | None = None  # lean or silhouette; None: by the query (silhouette for a label map)
    roll: bool = False  # search the camera's roll too, within ±roll_limit
    roll_limit: float = 10.0
    step_roll: float = 1.5
    coarse_roll: tuple[float, ...] = (0.0,)
    fov_range: tuple[float, float] | None = None  # search the horizontal field of view within it (degrees)
    step_fov: float = 2.0
    coarse_fov: int = 3  # fields of view across the range in the coarse stage
    cma_sigma_extra: tuple[float, float, float] = (0.2, 1.5, 2.0)  # z (m), roll, fov (degrees)
    global_step: float = 0.0  # > 0: a sweep of the AOI's free space at this step (m) adds seeds (a weak prior)
    global_yaw_step: float = 15.0
    global_factor: int = 4  # the sweep's images at 1 / global_factor of the query's size
    global_keep: int = 6  # the sweep's best distinct hypotheses join the seeds

    def as_dict(self) -> dict[str, Any]:
        return asdict(self)


SEARCH_PRESETS: dict[str, dict[str, Any]] = {
    "default": {},
    "fast": {"seeds": 2, "coarse_pitch": (0.0,), "keep": 2, "rounds_coarse": 3, "rounds": 1, "prune_after": 1,
             "cma_generations": 8, "cma_lambda": 16},
    "wide": {"global_step": 4.0, "keep": 4},
}
"""Named search schedules, each as its overrides of :class:`SearchConfig` (``citygeo locate --search``)."""


def search_preset(name: str, **overrides: Any) -> SearchConfig:
    """A named search schedule of :data:`SEARCH_PRESETS`, with overrides.

    Parameters
    ----------
    name : str
        ``default`` (the module doc's schedule) or ``fast`` (about a third of the hypotheses).
    **overrides
        :class:`SearchConfig` fields to set over the preset (``seeds``, ``height``, ...).

    Returns
    -------
    SearchConfig
        The schedule.

    Raises
    ------
    CityGeoError
        An unknown preset name.
    TypeError
        An override that is no :class:`SearchConfig` field.
    """
    if name not in SEARCH_PRESETS:
        raise CityGeoError(f"unknown search {name!r}; use {' or '.join(SEARCH_PRESETS)}")
    return SearchConfig(**{**SEARCH_PRESETS[name], **overrides})


@dataclass
class Answer:
    """One query's answer."""

    pose: np.ndarray  # POSE_COLUMNS: x, y, yaw, pitch, z (height above ground), roll, fov (degrees)
    score: float
    hypotheses: int
    seconds: float
    seeds: np.ndarray = field(default_factory=lambda: np.zeros((0, len(POSE_COLUMNS))))


POSE_COLUMNS = ("x", "y", "yaw_deg", "pitch_deg", "z", "roll_deg", "fov_deg")
"""The columns of a hypothesis in the search (the order of :data:`render.camera.POSE_ARRAY_COLUMNS`)."""
SCORES = ("lean", "silhouette")


def full_poses(poses: np.ndarray, z: float, fov: float) -> np.ndarray:
    """Poses (n, 4 to 7) completed to :data:`POSE_COLUMNS`: height ``z``, roll 0, field of view ``fov``."""
    p = np.atleast_2d(np.asarray(poses, np.float64))
    out = np.empty((len(p), len(POSE_COLUMNS)))
    out[:, 4:] = (z, 0.0, fov)
    out[:, :p.shape[1]] = p
    return out


class Scorers:
    """The AOI's scene and one :class:`render.compare.HypothesisScorer` per image reduction, built on first use
    (the Mitsuba variant is set up then) and shared by the searches over one AOI with one camera."""

    def __init__(self, bundle: Bundle, camera: Camera, variant: str | None = None) -> None:
        self.bundle = bundle
        self.camera = camera
        self.variant = variant
        self.scene: CityScene | None = None
        self.by_factor: dict[int, HypothesisScorer] = {}

    def get(self, factor: int) -> HypothesisScorer:
        """The scorer at ``1 / factor`` of the camera's size (the full size where ``factor`` does not divide it)."""
        if factor not in self.by_factor:
            if self.scene is None:
                setup_variant(self.variant)
                self.scene = CityScene(self.bundle.mesh())
            w, h = self.camera.width, self.camera.height
            if w % factor or h % factor:
                factor = 1
            self.by_factor[factor] = HypothesisScorer(self.scene, replace(self.camera, width=w // factor,
                                                                          height=h // factor))
        return self.by_factor[factor]


class Refiner:
    """Render-and-compare refinement in one AOI (see the module doc), independent of any network.

    ``camera`` is the query camera: hypotheses are rendered with it.
    """

    def __init__(self, bundle: Bundle, camera: Camera, *, refine: str = "local", config: SearchConfig | None = None,
                 variant: str | None = None) -> None:
        if refine not in REFINE:
            raise CityGeoError(f"--refine {refine!r}: use none or local")
        if not isinstance(camera, Camera):
            raise TypeError(f"camera: give a render.camera.Camera (render.store.dataset_camera(ds)), not {camera!r}")
        self.bundle = bundle
        self.grid = bundle.meta["grid"]
        self.camera_height = camera_height_of(self.grid)
        pitch = np.asarray(self.grid["pitch"], float)
        self.pitch_range = (float(pitch.min()) - 3.0, float(pitch.max()) + 3.0)
        self.refine = refine
        self.config = config or SearchConfig()
        self.scorers = Scorers(bundle, camera, variant)

    @property
    def camera(self) -> Camera:
        return self.scorers.camera

    def with_config(self, config: SearchConfig) -> Refiner:
        """The same search with another schedule, sharing this one's scene and scorers."""
        other = copy.copy(self)
        other.config = config
        return other

    # -- render and compare -------------------------------------------------------------------------------
    def scorer(self, factor: int) -> HypothesisScorer:
        """The scorer at ``1 / factor`` of the query's size (:class:`Scorers`)."""
        return self.scorers.get(factor)

    def ground(self, x: np.ndarray, y: np.ndarray) -> np.ndarray | float:
        if self.bundle.meta.get("terrain", "flat") == "flat":
            return 0.0
        return ground_height(self.bundle, x, y)

    def score(self, factor: int, query: PreparedQuery, hyp: np.ndarray) -> np.ndarray:
        """Scores of the hypotheses ``hyp`` (n, 7: :data:`POSE_COLUMNS`) against a query prepared by
        ``scorer(factor)``; the roll and field of view columns go to the tracer only where searched."""
        c = self.config
        k = 7 if c.fov_range is not None else 6 if c.roll else 5
        views = CameraPoses.from_array(hyp[:, :k], self.bundle.origin, self.ground(hyp[:, 0], hyp[:, 1]))
        return self.scorer(factor).score(query, views).score

    def score_mode(self, sky: np.ndarray | None) -> str:
        """The score of a query: the configured one, else silhouette where the query knows its sky (a label
        map), lean otherwise."""
        mode = self.config.score or ("silhouette" if sky is not None else "lean")
        if mode not in SCORES:
            raise CityGeoError(f"--score {mode!r}: use {' or '.join(SCORES)}")
        if mode == "silhouette" and sky is None:
            raise CityGeoError("--score silhouette needs to know the sky: a label map (--labels), or a query "
                               "dataset with depth images")
        return mode

    def prepare(self, factor: int, edges: np.ndarray, faces: np.ndarray, unknown: np.ndarray | None,
                sky: np.ndarray | None, mode: str, exact: bool = False) -> PreparedQuery:
        """A query for ``scorer(factor)`` (downsampled where ``factor`` > 1)."""
        if factor > 1:
            e, f = downsample_query(edges, faces, factor)
            unknown = None if unknown is None else downsample_mask(unknown, factor)
            sky = None if sky is None else downsample_mask(sky, factor) & (f == 0)  # a pixel is one or the other
            edges, faces = e, f
        return self.scorer(factor).prepare(edges, faces, exact, unknown=unknown, sky=sky, mode=mode)

    def localize(self, edges: np.ndarray, faces: np.ndarray, seeds: np.ndarray, *, unknown: np.ndarray | None = None,
                 sky: np.ndarray | None = None) -> Answer:
        """Refine ``seeds`` (m, 4 to 7 columns of :data:`POSE_COLUMNS`) against one query's edges and faces
        (h, w), with its unknown pixels (left out of the score) and sky where known; see the module doc."""
        t0 = time.perf_counter()
        c = self.config
        seeds = full_poses(np.asarray(seeds, np.float64), self.camera_height, self.camera.fov_deg)
        seeds = seeds[np.isfinite(seeds).all(axis=1)]
        if self.refine == "none" or len(seeds) == 0:
            return Answer(seeds[0] if len(seeds) else np.full(len(POSE_COLUMNS), np.nan), float("nan"), 0,
                          time.perf_counter() - t0, seeds)
        mode = self.score_mode(sky)
        fc = c.coarse_factor
        full = self.scorer(1)
        coarse = self.scorer(fc)
        fc = full.camera.width // coarse.camera.width
        qf = self.prepare(1, edges, faces, unknown, sky, mode)
        qc = self.prepare(fc, edges, faces, unknown, sky, mode) if fc > 1 else qf
        n_hyp = 0

        if c.global_step > 0:  # a sweep of the whole AOI: seeds where the prior is weak (a photo's label map)
            sweep, n = self._sweep(edges, faces, unknown, sky, mode, seeds)
            seeds = np.concatenate([seeds, sweep])
            n_hyp += n

        # coarse grid around every seed
        hyp = coarse_candidates(seeds, c)
        hyp = self._clip(hyp)
        s = self.score(fc, qc, hyp)
        n_hyp += len(hyp)
        cand, cs = _distinct_top(hyp, s, c.keep)

        # pattern search: at the coarse size, then at the query's size
        rng = np.random.default_rng(0)
        step0 = np.array([c.step_xy, c.step_yaw, c.step_pitch, c.step_z, c.step_roll, c.step_fov])
        steps = np.tile(step0, (len(cand), 1))
        if fc > 1:
            cand, cs, steps, n = self._climb(fc, qc, cand, cs, steps, c.rounds_coarse, rng)
            n_hyp += n
            cs = self.score(1, qf, cand)  # the candidates at the full size
            n_hyp += len(cand)
            steps = np.maximum(steps, step0 / 2)
        else:
            cs = self.score(1, qf, cand) if fc > 1 else cs
        rounds = c.rounds if fc > 1 else c.rounds_coarse + c.rounds
        first = min(c.prune_after, rounds)
        cand, cs, steps, n = self._climb(1, qf, cand, cs, steps, first, rng)
        n_hyp += n
        k = int(np.argmax(cs))
        cand, cs, steps, n = self._climb(1, qf, cand[k:k + 1], cs[k:k + 1], steps[k:k + 1], rounds - first, rng)
        n_hyp += n
        if c.cma_generations:
            sigma = np.array([c.cma_sigma[0], c.cma_sigma[0], c.cma_sigma[1], c.cma_sigma[2], *c.cma_sigma_extra])
            pose, sc, n = self._cma(1, qf, cand[0], float(cs[0]), sigma, c.cma_generations, rng)
            cand, cs = pose[None], np.array([sc])
            n_hyp += n
        if c.polish_rounds:  # the sharper score: edges on the same pixel
            qx = self.prepare(1, edges, faces, unknown, sky, mode, exact=True)
            px = self.score(1, qx, cand.copy())
            steps = np.maximum(steps, step0 / 4)
            cand, px, steps, n = self._climb(1, qx, cand, px, steps, c.polish_rounds, rng)
            n_hyp += n + 1
            cs = self.score(1, qf, cand.copy())
            n_hyp += 1
        best_pose, best_score = cand[0].copy(), float(cs[0])
        best_pose[2] %= 360.0
        return Answer(best_pose, best_score, n_hyp, time.perf_counter() - t0, seeds)

    def _sweep(self, edges: np.ndarray, faces: np.ndarray, unknown: np.ndarray | None, sky: np.ndarray | None,
               mode: str, seeds: np.ndarray) -> tuple[np.ndarray, int]:
        """The ``global_keep`` best distinct hypotheses of a sweep: positions every ``global_step`` m over the
        AOI outside the footprints, yaw every ``global_yaw_step``°, the grid's middle pitch, the seeds' height,
        and the ends and middle of a searched field-of-view range; scored at ``1 / global_factor`` size."""
        from citygeo.queries import footprint_union, inside_footprints

        c = self.config
        (ox, oy), (w, h) = self.bundle.origin, self.bundle.size
        xs = ox + np.arange(c.global_step / 2, w, c.global_step)
        ys = oy + np.arange(c.global_step / 2, h, c.global_step)
        gx, gy = (a.ravel() for a in np.meshgrid(xs, ys))
        free = ~inside_footprints(footprint_union(self.bundle), gx, gy)
        gx, gy = gx[free], gy[free]
        yaws = np.arange(0.0, 360.0, c.global_yaw_step)
        fovs = np.array([self.camera.fov_deg]) if c.fov_range is None else np.linspace(*c.fov_range, 3)
        pitch = float(np.mean(self.pitch_range))
        g = np.array(np.meshgrid(np.arange(len(gx)), yaws, fovs, indexing="ij")).reshape(3, -1)
        hyp = np.zeros((g.shape[1], len(POSE_COLUMNS)))
        idx = g[0].astype(int)
        hyp[:, 0], hyp[:, 1], hyp[:, 2], hyp[:, 3] = gx[idx], gy[idx], g[1], pitch
        hyp[:, 4], hyp[:, 6] = seeds[0, 4], g[2]
        f = c.global_factor
        full = self.scorer(1).camera
        if full.width % f or full.height % f:
            f = 1
        q = self.prepare(f, edges, faces, unknown, sky, mode)
        s = self.score(f, q, self._clip(hyp))
        top, _ = _distinct_top(hyp, s, c.global_keep)
        return top, len(hyp)

    def _climb(self, factor: int, query: PreparedQuery, cand: np.ndarray, cs: np.ndarray, steps: np.ndarray,
               rounds: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, np.ndarray, int]:
        """``rounds`` of pattern search from every candidate (see the module doc); returns the candidates,
        their scores and steps, and the number of hypotheses scored."""
        c = self.config
        free = _free(c)
        moves = _moves(c)
        last = np.zeros_like(cand)  # the last successful displacement of each candidate
        cap = np.array([c.step_xy, c.step_yaw, c.step_pitch, c.step_z, c.step_roll, c.step_fov]) * 2
        n_hyp = 0
        dim = cand.shape[1]
        for _ in range(rounds):
            act = np.flatnonzero(steps[:, 0] >= c.min_step_xy)
            if len(act) == 0:
                break
            rand = rng.normal(size=(c.random_moves, dim)) * free
            rand *= rng.uniform(0.5, c.random_reach, (c.random_moves, 1)) / np.abs(rand).max(axis=1, keepdims=True)
            m = np.concatenate([moves, rand])
            scale = np.concatenate([steps[act, :1], steps[act]], axis=1)  # x and y share the xy step
            nb = cand[act, None, :] + m[None] * scale[:, None, :]
            here, mom = cand[act, None, :], last[act, None, :]
            nb = np.concatenate([nb, here + mom, here + 2 * mom], axis=1)  # the pattern (momentum) moves
            k = nb.shape[1]
            nb = self._clip(nb.reshape(-1, dim))
            ns = self.score(factor, query, nb).reshape(len(act), k)
            n_hyp += len(nb)
            nb = nb.reshape(len(act), k, dim)
            if c.line_steps:  # a line search along the gradient of a linear fit to the neighbours' scores
                fd = np.flatnonzero(free)
                g = np.linalg.lstsq(m[:, fd], (ns[:, :len(m)] - cs[act, None]).T, rcond=None)[0].T  # (a, |fd|)
                g /= np.maximum(np.abs(g).max(axis=1, keepdims=True), 1e-12)
                t = np.asarray(c.line_steps, float)
                d = np.zeros((len(act), dim))
                d[:, fd] = g
                d *= scale
                line = self._clip((cand[act, None, :] + t[None, :, None] * d[:, None, :]).reshape(-1, dim))
                ls = self.score(factor, query, line).reshape(len(act), len(t))
                n_hyp += len(line)
                nb = np.concatenate([nb, line.reshape(len(act), len(t), dim)], axis=1)
                ns = np.concatenate([ns, ls], axis=1)
            j = np.argmax(ns, axis=1)
            top = ns[np.arange(len(act)), j]
            better = top > cs[act]
            new = nb[np.arange(len(act)), j]
            last[act] = np.where(better[:, None], new - cand[act], 0.0)
            cand[act[better]] = new[better]
            cs[act[better]] = top[better]
            steps[act[~better]] *= c.shrink
            steps[act[better]] = np.minimum(steps[act[better]] * c.grow, cap)
        return cand, cs, steps, n_hyp

    def _cma(self, factor: int, query: PreparedQuery, start: np.ndarray, score: float, sigma: np.ndarray, gens: int,
             rng: np.random.Generator) -> tuple[np.ndarray, float, int]:
        """A small CMA-style search from ``start``: ``cma_lambda`` samples a generation from a Gaussian whose
        mean and covariance follow the best ``cma_lambda // 4`` (rank-mu update around the old mean), so
        it learns the ridges where a sideways step and a turn change the view alike; the best pose seen."""
        c = self.config
        dims = np.flatnonzero(_free(c))
        d = len(dims)
        lam, mu = c.cma_lambda, max(2, c.cma_lambda // 4)
        w = np.log(mu + 0.5) - np.log(np.arange(1, mu + 1))
        w /= w.sum()
        mean = start[dims].copy()
        cov = np.diag(np.asarray(sigma[dims], float) ** 2)
        best, best_s = start.copy(), float(score)
        n = 0
        for _ in range(gens):
            try:
                root = np.linalg.cholesky(cov + 1e-9 * np.eye(d))
            except np.linalg.LinAlgError:
                root = np.diag(np.sqrt(np.maximum(np.diag(cov), 1e-9)))
            x = mean + rng.standard_normal((lam, d)) @ root.T
            hyp = np.tile(start, (lam, 1))
            hyp[:, dims] = x
            hyp = self._clip(hyp)
            sc = self.score(factor, query, hyp)
            n += lam
            order = np.argsort(-sc)
            if sc[order[0]] > best_s:
                best, best_s = hyp[order[0]].copy(), float(sc[order[0]])
            elite = hyp[order[:mu]][:, dims]
            dev = elite - mean
            cov = (1 - c.cma_rate) * cov + c.cma_rate * (w[:, None] * dev).T @ dev
            mean = w @ elite
        return best, best_s, n

    def _clip(self, hyp: np.ndarray) -> np.ndarray:
        c = self.config
        hyp[:, 3] = np.clip(hyp[:, 3], *self.pitch_range)
        lo, hi = c.height_range
        hyp[:, 4] = np.clip(hyp[:, 4], self.camera_height + lo, self.camera_height + hi)
        hyp[:, 5] = np.clip(hyp[:, 5], -c.roll_limit, c.roll_limit) if c.roll else 0.0
        if c.fov_range is not None:
            hyp[:, 6] = np.clip(hyp[:, 6], *c.fov_range)
        return hyp


def yaw_diff(a: float, b: float) -> float:
    """The angle between two yaws in degrees (0-180)."""
    return float(angle_diff_deg(a, b))


def _free(c: SearchConfig) -> np.ndarray:
    """(7,) 1 on the searched columns of :data:`POSE_COLUMNS`, else 0."""
    return np.array([1, 1, 1, 1, c.height, c.roll, c.fov_range is not None], np.float64)


def coarse_candidates(seeds: np.ndarray, c: SearchConfig) -> np.ndarray:
    """The coarse stage's hypotheses (n, 7) around the seeds: offsets of x, y, yaw and pitch (and roll
    values), and ``coarse_fov`` fields of view across a searched range."""
    xy = np.arange(-c.coarse_xy, c.coarse_xy + 1e-9, c.coarse_xy_step)
    yaw = np.arange(-c.coarse_yaw, c.coarse_yaw + 1e-9, c.coarse_yaw_step)
    roll = np.asarray(c.coarse_roll if c.roll else (0.0,), float)
    g = np.meshgrid(xy, xy, yaw, np.asarray(c.coarse_pitch, float), [0.0], roll, [0.0], indexing="ij")
    off = np.stack([a.ravel() for a in g], axis=1)
    hyp = (seeds[:, None, :] + off[None]).reshape(-1, len(POSE_COLUMNS))
    if c.fov_range is None:
        return hyp
    lo, hi = c.fov_range
    fovs = np.linspace(lo, hi, max(1, c.coarse_fov) + 2)[1:-1] if c.coarse_fov > 1 else np.array([(lo + hi) / 2])
    hyp = np.repeat(hyp, len(fovs), axis=0)
    hyp[:, 6] = np.tile(fovs, len(hyp) // len(fovs))
    return hyp


def _moves(c: SearchConfig) -> np.ndarray:
    """Pattern-search moves (unit steps on the columns of :data:`POSE_COLUMNS`): ±1 on each of x, y, yaw,
    pitch; the four xy diagonals; x and y each combined with ±yaw (a sideways step and a turn change a view
    alike); ±1 on each other searched column (z, roll, fov). 20 moves and 2 per searched extra."""
    e = np.eye(len(POSE_COLUMNS))
    m = [e[i] * s for i in range(4) for s in (-1.0, 1.0)]
    m += [e[0] * sx + e[1] * sy for sx in (-1.0, 1.0) for sy in (-1.0, 1.0)]
    m += [e[i] * s + e[2] * t for i in (0, 1) for s in (-1.0, 1.0) for t in (-1.0, 1.0)]
    for i in np.flatnonzero(_free(c)[4:]) + 4:
        m += [e[i], -e[i]]
    return np.stack(m)


def _distinct_top(hyp: np.ndarray, score: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
    """The ``k`` best hypotheses at least 1.5 m or 7.5° apart."""
    order = np.argsort(-score, kind="stable")
    chosen: list[int] = []
    for i in order:
        if all(np.hypot(*(hyp[i, :2] - hyp[j, :2])) > 1.5 or yaw_diff(hyp[i, 2], hyp[j, 2]) > 7.5 for j in chosen):
            chosen.append(int(i))
        if len(chosen) == k:
            break
    return hyp[chosen].copy(), score[chosen].copy()
