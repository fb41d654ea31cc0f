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

:data:`SEARCH_PRESETS` names the schedules: ``default`` (the one above) and ``fast`` (2 retrieval seeds,
one coarse pitch, 2 candidates and fewer rounds and generations: about a third of the hypotheses).

Every hypothesis is scored by :class:`render.compare.HypothesisScorer` (inside Dr.Jit; score =
(edge F-score within 1 px + faces IoU) / 2), rendered with the query's camera (the intrinsics of a query
are known; only its pose is sought). The answer is the best-scoring hypothesis seen.
"""

from __future__ import annotations

import copy
import time
from dataclasses import asdict, dataclass, field, replace
from typing import Any

import numpy as np

from citygeo.bundle import Bundle
from citygeo.errors import CityGeoError
from citygeo.queries import ground_height
from render.camera import Camera
from render.compare import HypothesisScorer, PreparedQuery, camera_inputs, downsample_query
from render.scene import CityScene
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

    def as_dict(self) -> dict[str, Any]:
        return asdict(self)


SEARCH_PRESETS: dict[str, dict[str, Any]] = {
    "default": {},
    "fast": {"seeds": 2, "coarse_pitch": (0.0,), "keep": 2, "rounds_coarse": 3, "rounds": 1, "prune_after": 1,
             "cma_generations": 8, "cma_lambda": 16},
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

    pose: np.ndarray  # x, y, yaw, pitch, z (height above ground)
    score: float
    hypotheses: int
    seconds: float
    seeds: np.ndarray = field(default_factory=lambda: np.zeros((0, 5)))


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
        self.camera_height = float(self.grid.get("camera_height", 1.7))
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
        """Scores of the hypotheses ``hyp`` (n, 5) against a query prepared by ``scorer(factor)``."""
        o, r = camera_inputs(hyp, self.bundle.origin, self.ground(hyp[:, 0], hyp[:, 1]))
        return self.scorer(factor).score(query, o, r).score

    def localize(self, edges: np.ndarray, faces: np.ndarray, seeds: np.ndarray) -> Answer:
        """Refine ``seeds`` (m, 4 or 5) against one query's edges and faces (h, w); see the module doc."""
        t0 = time.perf_counter()
        c = self.config
        seeds = np.asarray(seeds, np.float64)
        seeds = seeds[np.isfinite(seeds).all(axis=1)]
        if seeds.shape[1] == 4:
            seeds = np.concatenate([seeds, np.full((len(seeds), 1), self.camera_height)], axis=1)
        if self.refine == "none" or len(seeds) == 0:
            return Answer(seeds[0] if len(seeds) else np.full(5, np.nan), float("nan"), 0,
                          time.perf_counter() - t0, seeds)
        fc = c.coarse_factor
        full = self.scorer(1)
        coarse = self.scorer(fc)
        fc = full.camera.width // coarse.camera.width
        qf = full.prepare(edges, faces)
        qc = coarse.prepare(*downsample_query(edges, faces, fc)) if fc > 1 else qf
        n_hyp = 0

        # coarse grid around every seed
        off = _offsets(c)
        hyp = (seeds[:, None, :] + off[None]).reshape(-1, 5)
        hyp = self._clip(hyp)
        s = self.score(fc, qc, hyp)
        n_hyp += len(hyp)
        cand, cs = _distinct_top(hyp, s, c.keep)

        # pattern search: at the coarse size, then at the query's size
        rng = np.random.default_rng(0)
        steps = np.tile([c.step_xy, c.step_yaw, c.step_pitch, c.step_z], (len(cand), 1))
        if fc > 1:
            cand, cs, steps, n = self._climb(fc, qc, cand, cs, steps, c.rounds_coarse, rng)
            n_hyp += n
            cs = self.score(1, qf, cand)  # the candidates at the full size
            n_hyp += len(cand)
            steps = np.maximum(steps, [c.step_xy / 2, c.step_yaw / 2, c.step_pitch / 2, c.step_z / 2])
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
            sigma = np.array([c.cma_sigma[0], c.cma_sigma[0], c.cma_sigma[1], c.cma_sigma[2], c.step_z])
            pose, sc, n = self._cma(1, qf, cand[0], float(cs[0]), sigma, c.cma_generations, rng)
            cand, cs = pose[None], np.array([sc])
            n_hyp += n
        if c.polish_rounds:  # the sharper score: edges on the same pixel
            qx = self.scorer(1).prepare(edges, faces, exact=True)
            px = self.score(1, qx, cand.copy())
            steps = np.maximum(steps, [c.step_xy / 4, c.step_yaw / 4, c.step_pitch / 4, c.step_z / 4])
            cand, px, steps, n = self._climb(1, qx, cand, px, steps, c.polish_rounds, rng)
            n_hyp += n + 1
            cs = self.score(1, qf, cand.copy())
            n_hyp += 1
        best_pose, best_score = cand[0].copy(), float(cs[0])
        best_pose[2] %= 360.0
        return Answer(best_pose, best_score, n_hyp, time.perf_counter() - t0, seeds)

    def _climb(self, factor: int, query: PreparedQuery, cand: np.ndarray, cs: np.ndarray, steps: np.ndarray,
               rounds: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, np.ndarray, int]:
        """``rounds`` of pattern search from every candidate (see the module doc); returns the candidates,
        their scores and steps, and the number of hypotheses scored."""
        c = self.config
        moves = _moves(c.height)
        last = np.zeros_like(cand)  # the last successful displacement of each candidate
        cap = np.array([c.step_xy, c.step_yaw, c.step_pitch, c.step_z]) * 2
        n_hyp = 0
        for _ in range(rounds):
            act = np.flatnonzero(steps[:, 0] >= c.min_step_xy)
            if len(act) == 0:
                break
            rand = rng.normal(size=(c.random_moves, 5))
            rand[:, 4] = rand[:, 4] if c.height else 0.0
            rand *= rng.uniform(0.5, c.random_reach, (c.random_moves, 1)) / np.abs(rand).max(axis=1, keepdims=True)
            m = np.concatenate([moves, rand])
            scale = np.stack([steps[act, 0], steps[act, 0], steps[act, 1], steps[act, 2], steps[act, 3]], 1)
            nb = cand[act, None, :] + m[None] * scale[:, None, :]
            here, mom = cand[act, None, :], last[act, None, :]
            nb = np.concatenate([nb, here + mom, here + 2 * mom], axis=1)  # the pattern (momentum) moves
            k = nb.shape[1]
            nb = self._clip(nb.reshape(-1, 5))
            ns = self.score(factor, query, nb).reshape(len(act), k)
            n_hyp += len(nb)
            nb = nb.reshape(len(act), k, 5)
            if c.line_steps:  # a line search along the gradient of a linear fit to the neighbours' scores
                g = np.linalg.lstsq(m[:, :4], (ns[:, :len(m)] - cs[act, None]).T, rcond=None)[0].T  # (a, 4)
                g /= np.maximum(np.abs(g).max(axis=1, keepdims=True), 1e-12)
                t = np.asarray(c.line_steps, float)
                d = np.concatenate([g, np.zeros((len(act), 1))], axis=1) * scale
                line = self._clip((cand[act, None, :] + t[None, :, None] * d[:, None, :]).reshape(-1, 5))
                ls = self.score(factor, query, line).reshape(len(act), len(t))
                n_hyp += len(line)
                nb = np.concatenate([nb, line.reshape(len(act), len(t), 5)], axis=1)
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
        d = 5 if c.height else 4
        lam, mu = c.cma_lambda, max(2, c.cma_lambda // 4)
        w = np.log(mu + 0.5) - np.log(np.arange(1, mu + 1))
        w /= w.sum()
        mean = start[:d].copy()
        cov = np.diag(np.asarray(sigma[:d], float) ** 2)
        best, best_s = start.copy(), float(score)
        n = 0
        for _ in range(gens):
            try:
                root = np.linalg.cholesky(cov + 1e-9 * np.eye(d))
            except np.linalg.LinAlgError:
                root = np.diag(np.sqrt(np.maximum(np.diag(cov), 1e-9)))
            x = mean + rng.standard_normal((lam, d)) @ root.T
            hyp = np.tile(start, (lam, 1))
            hyp[:, :d] = x
            hyp = self._clip(hyp)
            sc = self.score(factor, query, hyp)
            n += lam
            order = np.argsort(-sc)
            if sc[order[0]] > best_s:
                best, best_s = hyp[order[0]].copy(), float(sc[order[0]])
            elite = hyp[order[:mu], :d]
            dev = elite - mean
            cov = (1 - c.cma_rate) * cov + c.cma_rate * (w[:, None] * dev).T @ dev
            mean = w @ elite
        return best, best_s, n

    def _clip(self, hyp: np.ndarray) -> np.ndarray:
        hyp[:, 3] = np.clip(hyp[:, 3], *self.pitch_range)
        lo, hi = self.config.height_range
        hyp[:, 4] = np.clip(hyp[:, 4], self.camera_height + lo, self.camera_height + hi)
        return hyp


def yaw_diff(a: float, b: float) -> float:
    """The angle between two yaws in degrees (0-180)."""
    d = (a - b) % 360.0
    return min(d, 360.0 - d)


def _offsets(c: SearchConfig) -> np.ndarray:
    """The coarse stage's offsets (n, 5) around a seed."""
    xy = np.arange(-c.coarse_xy, c.coarse_xy + 1e-9, c.coarse_xy_step)
    yaw = np.arange(-c.coarse_yaw, c.coarse_yaw + 1e-9, c.coarse_yaw_step)
    g = np.meshgrid(xy, xy, yaw, np.asarray(c.coarse_pitch, float), [0.0], indexing="ij")
    return np.stack([a.ravel() for a in g], axis=1)


def _moves(height: bool) -> np.ndarray:
    """Pattern-search moves (unit steps on x, y, yaw, pitch, z): ±1 on each of x, y, yaw, pitch; the four
    xy diagonals; x and y each combined with ±yaw (a sideways step and a turn change a view alike); with
    ``height`` ±1 on z too. 20 moves (22)."""
    m = [np.eye(5)[i] * s for i in range(4) for s in (-1.0, 1.0)]
    m += [np.array([sx, sy, 0, 0, 0.0]) for sx in (-1.0, 1.0) for sy in (-1.0, 1.0)]
    m += [np.eye(5)[i] * s + np.eye(5)[2] * t for i in (0, 1) for s in (-1.0, 1.0) for t in (-1.0, 1.0)]
    if height:
        m += [np.eye(5)[4], -np.eye(5)[4]]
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
