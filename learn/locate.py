"""Localizing unseen views: the network's answer, then render-and-compare refinement.

A query is a view's lean images (edges and faces, optionally depth), from any pose: off the grid, at
another camera height or field of view, corrupted (:mod:`render.corrupt`), or a photo's segmentation.

1. **Seeds.** The trained network's answer (the *prior*), plus the poses of the ``seeds`` most similar
   training-grid views by :mod:`learn.retrieval`'s ``thumb`` descriptor (20x15 thumbnails of the network
   input, cosine similarity; near-duplicates, within 3 m and 15° of an earlier seed, are skipped). Seeds
   start at the grid's camera height.
2. **Coarse stage** (images at ``1 / coarse_factor`` of the query's size, the query downsampled by
   :func:`render.compare.downsample_query`): around every seed a grid of ``±coarse_xy`` m at
   ``coarse_xy_step``, ``±coarse_yaw``° at ``coarse_yaw_step`` and the pitch offsets ``coarse_pitch``
   (pitch clipped to the grid's range widened by 3°). The ``keep`` best hypotheses that are at least
   1.5 m or 7.5° apart go on.
3. **Local refinement** (pattern search): per candidate 20 moves (±s on each of x, y, yaw, pitch, the
   four xy diagonals, and x or y combined with a turn), ``random_moves`` random directions, two momentum
   moves (the last successful displacement, once and twice) and a line search along the gradient of a
   linear fit to the neighbours' scores; plus ``±s_z`` on the camera height when ``height`` is on. A
   candidate moves to its best hypothesis when that scores higher and its steps grow by ``grow``, else
   they shrink by ``shrink``. ``rounds_coarse`` rounds run at the coarse size, then ``rounds`` at the
   query's size (only the best candidate after ``prune_after`` of them).
4. **CMA stage**: ``cma_generations`` generations of ``cma_lambda`` samples from a Gaussian around the
   best candidate (initial standard deviations ``cma_sigma``) whose mean and covariance follow the best
   quarter of each generation (a rank-mu update). It learns the ridges of the score (a sideways step and
   a turn change a view alike), where the axis-aligned search stalls: from poses perturbed by about 2 m,
   5° and 2°, the share refined to within 1 m went from 0.77 to 0.93 (30 clean demo queries).

``search_preset("fast")`` uses 2 retrieval seeds, one coarse pitch, 2 candidates and fewer rounds and
generations (about a third of the hypotheses).

Every hypothesis is scored by :class:`render.compare.HypothesisScorer` (inside Dr.Jit; score =
(edge F-score within 1 px + faces IoU) / 2). The answer is the best-scoring hypothesis seen.

Measures (``metrics.json``; :func:`locate_metrics`): n, within_1m / within_2m / within_5m (share of
queries with a position error below 1, 2, 5 m), xy_err_median_m, xy_err_mean_m, yaw_err_median_deg,
pitch_err_median_deg, ms_per_query (wall time per query: the network and retrieval of the whole set
divided by n, plus the query's own refinement), and ``prior``: the same for the network alone. For a
grid dataset's split (train: tasks A/B's 1nn and 3nn; test: task C's D<1 / D<3 in 2D and 4D, see
:mod:`learn.metrics`) those measures too, for both.
"""

from __future__ import annotations

import json
import os
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from citygeo.errors import CityGeoError
from citygeo.io import OutputKind
from render.verify import verify_chunks

PRED_COLUMNS = ("view", "x", "y", "yaw_deg", "pitch_deg", "prior_x", "prior_y", "prior_yaw_deg",
                "prior_pitch_deg", "pred_x", "pred_y", "pred_yaw_deg", "pred_pitch_deg", "score", "ms")
METRIC_KEYS = ("n", "within_1m", "within_2m", "within_5m", "xy_err_median_m", "xy_err_mean_m",
               "yaw_err_median_deg", "pitch_err_median_deg", "ms_per_query")
PAPER_KEYS = ("1nn", "3nn", "D<1_2d", "D<3_2d", "D<1_4d", "D<3_4d")
REFINE = ("none", "local")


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


def search_preset(name: str, **overrides: Any) -> SearchConfig:
    """``default`` (the module doc's schedule) or ``fast`` (2 retrieval seeds, one coarse pitch, 2 candidates,
    fewer rounds and generations: about a third of the hypotheses)."""
    presets = {"default": {}, "fast": {"seeds": 2, "coarse_pitch": (0.0,), "keep": 2, "rounds_coarse": 3,
                                      "rounds": 1, "prune_after": 1, "cma_generations": 8, "cma_lambda": 16}}
    if name not in presets:
        raise CityGeoError(f"unknown search {name!r}; use {' or '.join(presets)}")
    return SearchConfig(**{**presets[name], **overrides})


@dataclass
class Answer:
    """One query's answer."""

    pose: np.ndarray  # x, y, yaw, pitch, z (height above ground)
    score: float
    hypotheses: int
    seconds: float
    seeds: np.ndarray = field(default_factory=lambda: np.zeros((0, 5)))


class Refiner:
    """Render-and-compare refinement in one AOI (see the module doc), independent of any network.

    ``camera`` (width, height, fov) is the query camera: hypotheses are rendered with it (the intrinsics of
    a query are known; only its pose is sought).
    """

    def __init__(self, bundle: Any, camera: tuple[int, int, float], *, refine: str = "local",
                 config: SearchConfig | None = None, variant: str | None = None) -> None:
        if refine not in REFINE:
            raise CityGeoError(f"--refine {refine!r}: use none or local")
        self.bundle = bundle
        self.grid = bundle.meta["grid"]
        self.camera_height = float(self.grid.get("camera_height", 1.7))
        pitch = np.asarray(self.grid["pitch"], float)
        self.pitch_range = (float(pitch.min()) - 3.0, float(pitch.max()) + 3.0)
        self.refine = refine
        self.config = config or SearchConfig()
        self.camera = camera
        self.variant = variant
        self._scorers: dict[int, Any] = {}

    # -- render and compare -------------------------------------------------------------------------------
    def scorer(self, factor: int) -> Any:
        if factor not in self._scorers:
            from render.camera import Camera
            from render.compare import HypothesisScorer
            from render.scene import CityScene
            from render.variant import setup_variant

            if not self._scorers:
                setup_variant(self.variant)
                self._scene = CityScene(self.bundle.mesh())
            w, h, fov = self.camera
            if w % factor or h % factor:
                factor = 1
            self._scorers[factor] = HypothesisScorer(self._scene, Camera(w // factor, h // factor, fov))
        return self._scorers[factor]

    def ground(self, x: np.ndarray, y: np.ndarray) -> np.ndarray | float:
        if self.bundle.meta.get("terrain", "flat") == "flat":
            return 0.0
        from citygeo.queries import ground_height

        return ground_height(self.bundle, x, y)

    def _score(self, factor: int, query: Any, hyp: np.ndarray) -> np.ndarray:
        from render.compare import camera_inputs

        o, r = camera_inputs(hyp, self.bundle.origin, self.ground(hyp[:, 0], hyp[:, 1]))
        return self.scorer(factor).score(query, o, r).score

    def localize(self, edges: np.ndarray, faces: np.ndarray, seeds: np.ndarray) -> Answer:
        """Refine ``seeds`` (m, 4 or 5) against one query's edges and faces (h, w); see the module doc."""
        from render.compare import downsample_query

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
        s = self._score(fc, qc, hyp)
        n_hyp += len(hyp)
        cand, cs = _distinct_top(hyp, s, c.keep)

        # pattern search: at the coarse size, then at the query's size
        rng = np.random.default_rng(0)
        steps = np.tile([c.step_xy, c.step_yaw, c.step_pitch, c.step_z], (len(cand), 1))
        if fc > 1:
            cand, cs, steps, n = self._climb(fc, qc, cand, cs, steps, c.rounds_coarse, rng)
            n_hyp += n
            cs = self._score(1, qf, cand)  # the candidates at the full size
            n_hyp += len(cand)
            steps = np.maximum(steps, [c.step_xy / 2, c.step_yaw / 2, c.step_pitch / 2, c.step_z / 2])
        else:
            cs = self._score(1, qf, cand) if fc > 1 else cs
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
            px = self._score(1, qx, cand.copy())
            steps = np.maximum(steps, [c.step_xy / 4, c.step_yaw / 4, c.step_pitch / 4, c.step_z / 4])
            cand, px, steps, n = self._climb(1, qx, cand, px, steps, c.polish_rounds, rng)
            n_hyp += n + 1
            cs = self._score(1, qf, cand.copy())
            n_hyp += 1
        best_pose, best_score = cand[0].copy(), float(cs[0])
        best_pose[2] %= 360.0
        return Answer(best_pose, best_score, n_hyp, time.perf_counter() - t0, seeds)

    def _climb(self, factor: int, query: Any, cand: np.ndarray, cs: np.ndarray, steps: np.ndarray, rounds: int,
               rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, np.ndarray, int]:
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
            ns = self._score(factor, query, nb).reshape(len(act), k)
            n_hyp += len(nb)
            nb = nb.reshape(len(act), k, 5)
            if c.line_steps:  # a line search along the gradient of a linear fit to the neighbours' scores
                g = np.linalg.lstsq(m[:, :4], (ns[:, :len(m)] - cs[act, None]).T, rcond=None)[0].T  # (a, 4)
                g /= np.maximum(np.abs(g).max(axis=1, keepdims=True), 1e-12)
                t = np.asarray(c.line_steps, float)
                d = np.concatenate([g, np.zeros((len(act), 1))], axis=1) * scale
                line = self._clip((cand[act, None, :] + t[None, :, None] * d[:, None, :]).reshape(-1, 5))
                ls = self._score(factor, query, line).reshape(len(act), len(t))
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

    def _cma(self, factor: int, query: Any, start: np.ndarray, score: float, sigma: np.ndarray, gens: int,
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
            sc = self._score(factor, query, hyp)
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



class Localizer(Refiner):
    """A trained run, its AOI's scene and retrieval database, ready to localize queries.

    ``camera``: the query camera (default: the run's dataset's size and field of view).
    """

    def __init__(self, run_dir: str | Path, aoi_dir: str | Path | None = None, *,
                 camera: tuple[int, int, float] | None = None, refine: str = "local",
                 config: SearchConfig | None = None, device: str = "cpu", variant: str | None = None) -> None:
        from citygeo.bundle import read_bundle
        from learn.evaluate import load_model
        from learn.labels import LabelCodec
        from learn.runs import read_config
        from learn.runtime import resolve_device

        if refine not in REFINE:
            raise CityGeoError(f"--refine {refine!r}: use none or local")
        self.run_dir = Path(run_dir)
        self.cfg = read_config(self.run_dir)
        self.device = resolve_device(device)
        self.model, ckpt = load_model(self.run_dir, None, self.device)
        self.channels = tuple(ckpt["channels"])
        self.image_hw = tuple(int(v) for v in self.cfg["image_hw"])
        self.codec = LabelCodec(ckpt["aoi"]["origin"], ckpt["aoi"]["size"], ckpt["orientation"])
        self.aoi = self.cfg["aoi"]
        aoi_dir = aoi_dir or self.cfg.get("aoi_dir")
        if not aoi_dir:
            raise CityGeoError(f"{run_dir}: the run does not name its AOI bundle; pass --aoi")
        bundle = read_bundle(aoi_dir)
        check_same_aoi(bundle.meta, self.aoi, f"--aoi {aoi_dir}", f"the run {run_dir}")
        stored = self.cfg.get("stored_wh") or [self.image_hw[1], self.image_hw[0]]
        self.stored_wh = (int(stored[0]), int(stored[1]))
        super().__init__(bundle, camera or (*self.stored_wh, _run_fov(self.cfg)), refine=refine, config=config,
                         variant=variant)
        self._db: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None

    # -- the network and retrieval -------------------------------------------------------------------------
    def predict(self, images: np.ndarray) -> np.ndarray:
        """Network answers (n, 4: x, y, yaw, pitch) of network inputs (n, C, h, w) float32."""
        import torch

        out = []
        with torch.inference_mode():
            for s in range(0, len(images), 256):
                x = torch.from_numpy(np.ascontiguousarray(images[s:s + 256])).to(self.device)
                out.append(self.model(x).float().cpu().numpy())
        p = self.codec.decode(np.concatenate(out) if out else np.zeros((0, 6), np.float32))
        return np.stack([p["x"], p["y"], p["yaw_deg"], p["pitch_deg"]], axis=1)

    def database(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Thumbnail descriptors, their mean and the poses (x, y, yaw, pitch) of the run's training views."""
        if self._db is None:
            from learn import data as D
            from learn.evaluate import _dataset_path
            from learn.retrieval import Describer, normalize
            from render.store import open_dataset

            ds = open_dataset(_dataset_path(self.cfg, None, "the retrieval seeds need it: restore it, or pass "
                                                             "--refine none (the network's answer alone)"))
            views = D.select_views(ds, "train")
            verify_chunks(ds, self.channels, views["view"].to_numpy())
            factor = D.reduction_factor(D.store_size(ds), (self.image_hw[1], self.image_hw[0]))
            lv = D.LeanViews(ds, views["view"].to_numpy(), None, self.channels, factor)
            describe = Describer("thumb", self.channels)
            raw = np.concatenate([describe(lv.images(np.arange(s, min(len(views), s + 2048))))
                                  for s in range(0, len(views), 2048)])
            mean = raw.mean(0, keepdims=True).astype(np.float32)
            poses = views[["x", "y", "yaw_deg", "pitch_deg"]].to_numpy(np.float64)
            self._db = (normalize(raw, mean), mean, poses)
        return self._db

    def retrieve(self, images: np.ndarray, k: int) -> np.ndarray:
        """(n, k', 4) poses of the most similar distinct training views (k' <= k)."""
        from learn.retrieval import Describer, normalize, search

        if k <= 0 or len(images) == 0:
            return np.zeros((len(images), 0, 4))
        db, mean, poses = self.database()
        q = normalize(Describer("thumb", self.channels)(images), mean)
        _, rows = search(q, db, min(len(db), 8 * k))
        out = np.full((len(images), k, 4), np.nan)
        for i, r in enumerate(rows):
            chosen: list[np.ndarray] = []
            for p in poses[r]:
                if all(np.hypot(*(p[:2] - c[:2])) > 3.0 or _yaw_diff(p[2], c[2]) > 15.0 for c in chosen):
                    chosen.append(p)
                if len(chosen) == k:
                    break
            out[i, :len(chosen)] = chosen
        return out

def _run_fov(cfg: dict[str, Any]) -> float:
    """The field of view the run's dataset was rendered with (60 where unknown)."""
    for cand in (cfg.get("dataset"), cfg.get("dataset_abs")):
        if cand and (Path(cand) / "render.json").is_file():
            return float(json.loads((Path(cand) / "render.json").read_text()).get("fov_deg", 60.0))
    return 60.0


def _yaw_diff(a: float, b: float) -> float:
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
        if all(np.hypot(*(hyp[i, :2] - hyp[j, :2])) > 1.5 or _yaw_diff(hyp[i, 2], hyp[j, 2]) > 7.5 for j in chosen):
            chosen.append(int(i))
        if len(chosen) == k:
            break
    return hyp[chosen].copy(), score[chosen].copy()


# -- checks ---------------------------------------------------------------------------------------------

def check_same_aoi(meta: dict[str, Any], run_aoi: dict[str, Any], what: str, run_what: str) -> None:
    """The same AOI frame: CRS, origin and size (a query from another AOI cannot be localized here)."""
    from pyproj import CRS

    def crs(m: dict[str, Any]) -> Any:
        text = m.get("crs_wkt") or m.get("crs")
        return CRS.from_user_input(text) if text else None

    a, b = crs(meta), crs(run_aoi)
    if a is not None and b is not None and not a.equals(b):
        raise CityGeoError(f"{what} is in {a.name}, {run_what} in {b.name}: not the same AOI")
    for key in ("origin", "size"):
        if not np.allclose(np.asarray(meta.get(key, [np.nan]), float), np.asarray(run_aoi.get(key, [np.nan]), float),
                           atol=1e-6):
            raise CityGeoError(f"{what} is another AOI than {run_what} ({key} {meta.get(key)} against "
                               f"{run_aoi.get(key)}); localize queries of the AOI the network was trained on")


# -- measures -------------------------------------------------------------------------------------------

def locate_metrics(true: dict[str, np.ndarray], pred: dict[str, np.ndarray], ms: np.ndarray) -> dict[str, Any]:
    """The localization measures of answers against the truth (see the module doc)."""
    from learn.metrics import pose_errors

    n = len(true["x"])
    if n == 0:
        return {k: None for k in METRIC_KEYS} | {"n": 0}
    e = pose_errors(true, pred)
    xy = e["xy_m"]
    return {"n": int(n), "within_1m": float(np.mean(xy < 1)), "within_2m": float(np.mean(xy < 2)),
            "within_5m": float(np.mean(xy < 5)), "xy_err_median_m": float(np.median(xy)),
            "xy_err_mean_m": float(np.mean(xy)), "yaw_err_median_deg": float(np.median(e["yaw_deg"])),
            "pitch_err_median_deg": float(np.median(e["pitch_deg"])), "ms_per_query": float(np.mean(ms))}


def paper_metrics(aoi: dict[str, Any], poses: pd.DataFrame, queries: pd.DataFrame, split: str,
                  pred: dict[str, np.ndarray]) -> dict[str, Any]:
    """The paper's measures of answers to grid queries of ``split`` (``poses``: the grid dataset's table)."""
    from learn.metrics import Grid, NearestGridPose, per_view, summarize

    grid = Grid.from_aoi(aoi)
    true = {k: queries[k].to_numpy(np.float64) for k in ("x", "y", "yaw_deg", "pitch_deg")}
    matcher = true_ids = None
    if split == "train":
        ref = poses[(poses["split"].astype(str) == "train") & poses["valid"].astype(bool) & (poses["view"] >= 0)]
        matcher = NearestGridPose(grid, grid.units(*(ref[k].to_numpy() for k in true)), ref["pose"].to_numpy())
        true_ids = queries["pose"].to_numpy()
    s = summarize(per_view(grid, true, pred, matcher, true_ids))
    return {k: s[k] for k in PAPER_KEYS if s.get(k) is not None}


# -- datasets -------------------------------------------------------------------------------------------

def _query_camera(meta: dict[str, Any]) -> tuple[int, int, float]:
    return int(meta["width"]), int(meta["height"]), float(meta.get("fov_deg", 60.0))


def select_queries(ds: Any, split: str | None, limit: int | None) -> tuple[pd.DataFrame, str | None]:
    """The valid rendered query views (and the grid split they come from, if any)."""
    p = ds.poses
    is_grid = "split" in p.columns and set(p["split"].astype(str).unique()) <= {"train", "test"}
    if is_grid:
        split = split or "test"
        if split not in ("train", "test"):
            raise CityGeoError(f"--split {split!r}: use train or test for a grid dataset")
        p = p[p["split"].astype(str) == split]
    elif split not in (None, "all"):
        raise CityGeoError(f"--split {split}: {ds.root} is not a grid dataset (no train/test split)")
    q = p[p["valid"].astype(bool) & (p["view"] >= 0)].sort_values("view").reset_index(drop=True)
    if len(q) == 0:
        raise CityGeoError(f"{ds.root}: no valid query views{f' in split {split!r}' if is_grid else ''}")
    if limit is not None:
        if limit < 1:
            raise CityGeoError(f"--limit {limit}: must be at least 1")
        if limit < len(q):
            q = q.iloc[np.unique(np.linspace(0, len(q) - 1, limit).round().astype(np.int64))].reset_index(drop=True)
    truth = [c for c in ("x", "y", "yaw_deg", "pitch_deg") if c in q.columns]
    if truth and len(truth) < 4:
        raise CityGeoError(f"{ds.root}: the query table has only some pose columns ({', '.join(truth)})")
    for c in truth:
        bad = ~np.isfinite(q[c].to_numpy(np.float64))
        if bad.any():
            raise CityGeoError(f"{ds.root}: {int(bad.sum())} query pose(s) have a missing or non-finite {c}")
    return q, (split if is_grid else None)


def localize_dataset(run_dir: str | Path, queries_dir: str | Path, out_dir: str | Path | None = None, *,
                     aoi_dir: str | Path | None = None, refine: str = "local", seeds: int | None = None,
                     split: str | None = None, limit: int | None = None, config: SearchConfig | None = None,
                     device: str = "cpu", progress: bool = False, localizer: Localizer | None = None
                     ) -> dict[str, Any]:
    """Localize every valid view of a query dataset; writes ``out_dir/predictions.parquet`` and
    ``out_dir/metrics.json`` (built in a temporary folder and moved into place) when ``out_dir`` is given.
    Returns ``{"metrics": ..., "predictions": DataFrame, "answers": [Answer]}``."""
    from learn import data as D
    from learn.runtime import auto_threads, set_threads
    from render.store import open_dataset

    inputs = [run_dir, queries_dir, aoi_dir]
    if out_dir is not None:
        _check_out(Path(out_dir), inputs)
    ds = open_dataset(queries_dir)
    config = replace(config or SearchConfig())
    if seeds is not None:
        if seeds < 0:
            raise CityGeoError(f"--seeds {seeds}: must be 0 or more")
        config.seeds = int(seeds)
    if localizer is None:
        localizer = Localizer(run_dir, aoi_dir, camera=_query_camera(ds.meta), refine=refine, config=config,
                              device=device)
    loc = localizer
    check_same_aoi(ds.meta.get("aoi", {}), loc.aoi, f"the query dataset {ds.root}", f"the run {run_dir}")
    queries, grid_split = select_queries(ds, split, limit)
    D.check_channels(ds, "+".join(loc.channels))
    if loc.refine == "local":
        D.check_channels(ds, "edges+faces")
    if loc.device.type == "cpu":
        set_threads(auto_threads())
    factor = D.reduction_factor(D.store_size(ds), (loc.image_hw[1], loc.image_hw[0]))
    t0 = time.perf_counter()
    views = queries["view"].to_numpy()
    verify_chunks(ds, sorted(set(loc.channels) | ({"edges", "faces"} if loc.refine == "local" else set())), views)
    images = D.LeanViews(ds, views, None, loc.channels, factor).images(np.arange(len(views)))
    read_s = time.perf_counter() - t0
    db_s = 0.0
    if loc.refine == "local" and loc.config.seeds > 0:
        t = time.perf_counter()
        loc.database()  # the retrieval index: built once, not a per-query cost
        db_s = time.perf_counter() - t
    t1 = time.perf_counter()
    prior = loc.predict(images)
    retrieved = loc.retrieve(images, loc.config.seeds) if loc.refine == "local" else np.zeros((len(views), 0, 4))
    shared_s = time.perf_counter() - t1
    edges = ds.read("edges", views) if loc.refine == "local" else None
    faces = ds.read("faces", views) if loc.refine == "local" else None
    answers: list[Answer] = []
    cpu0 = time.process_time()
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=len(views), desc="locate", unit="query", leave=False, disable=None)
    for i in range(len(views)):
        seeds_i = np.concatenate([prior[i:i + 1], retrieved[i]], axis=0)
        if loc.refine == "local":
            answers.append(loc.localize(edges[i], faces[i], seeds_i))
        else:
            answers.append(Answer(np.append(prior[i], loc.camera_height), float("nan"), 0, 0.0, seeds_i))
        if bar is not None:
            bar.update()
    if bar is not None:
        bar.close()
    cpu_s = time.process_time() - cpu0
    ms = np.array([1e3 * (a.seconds + shared_s / len(views)) for a in answers])
    pred_pose = np.stack([a.pose for a in answers])
    pred = {"x": pred_pose[:, 0], "y": pred_pose[:, 1], "yaw_deg": pred_pose[:, 2] % 360.0,
            "pitch_deg": pred_pose[:, 3]}
    prior_d = {"x": prior[:, 0], "y": prior[:, 1], "yaw_deg": prior[:, 2], "pitch_deg": prior[:, 3]}
    rows: dict[str, Any] = {"view": views}
    has_truth = all(c in queries.columns for c in ("x", "y", "yaw_deg", "pitch_deg"))
    if has_truth:
        rows.update({c: queries[c].to_numpy(np.float64) for c in ("x", "y", "yaw_deg", "pitch_deg")})
    rows.update({f"prior_{k}": v for k, v in prior_d.items()})
    rows.update({f"pred_{k}": v for k, v in pred.items()})
    rows.update(score=np.array([a.score for a in answers], np.float64), ms=ms)
    predictions = pd.DataFrame(rows)
    prior_ms = np.full(len(views), 1e3 * shared_s / len(views))
    metrics: dict[str, Any]
    if has_truth:
        true = {c: queries[c].to_numpy(np.float64) for c in ("x", "y", "yaw_deg", "pitch_deg")}
        metrics = locate_metrics(true, pred, ms)
        metrics["prior"] = locate_metrics(true, prior_d, prior_ms)
        if grid_split is not None:
            metrics.update(paper_metrics(ds.meta["aoi"], ds.poses, queries, grid_split, pred))
            metrics["prior"].update(paper_metrics(ds.meta["aoi"], ds.poses, queries, grid_split, prior_d))
    else:
        metrics = {"n": len(views), "ms_per_query": float(np.mean(ms)),
                   "prior": {"n": len(views), "ms_per_query": float(np.mean(prior_ms))}}
    metrics.update({
        "refine": loc.refine, "split": grid_split, "queries": str(ds.root), "run": str(loc.run_dir),
        "hypotheses_per_query": float(np.mean([a.hypotheses for a in answers])),
        "refine_cpu_ms_per_query": round(1e3 * cpu_s / len(views), 1),  # all threads: robust to a shared machine
        "load_average": round(os.getloadavg()[0], 2),
        "read_s": round(read_s, 3), "network_and_retrieval_s": round(shared_s, 3), "database_s": round(db_s, 3),
        "camera": list(_query_camera(ds.meta)), "search": loc.config.as_dict(),
        "corruption": ds.meta.get("corruption"),
    })
    if out_dir is not None:
        write_outputs(out_dir, predictions, metrics, inputs)
    return {"metrics": metrics, "predictions": predictions, "answers": answers}


def is_locate_output(folder: Path) -> bool:
    """A locate output made before output markers: metrics.json of a localization, and no run config."""
    from citygeo.io import read_json

    m = read_json(Path(folder) / "metrics.json", missing_ok=True)
    run_config = (Path(folder) / "config.json").exists()
    return isinstance(m, dict) and {"refine", "queries", "run"} <= set(m) and not run_config


LOCATE_KIND = OutputKind("locate", "a locate output", ("predictions.parquet", "metrics.json"), legacy=is_locate_output)
"""The output rule's kind of a ``citygeo locate`` folder (:mod:`citygeo.io`)."""


def _check_out(out: Path, inputs: list[Any] | tuple[Any, ...] = ()) -> Path:
    from citygeo.io import check_output_dir

    return check_output_dir(out, LOCATE_KIND, inputs)


def write_outputs(out_dir: str | Path, predictions: pd.DataFrame, metrics: dict[str, Any],
                  inputs: list[Any] | tuple[Any, ...] = ()) -> Path:
    """``predictions.parquet`` and ``metrics.json`` into ``out_dir``, the folder replaced whole (the output rule
    of :mod:`citygeo.io`: never onto or around ``inputs``, never a folder that is not a locate output)."""
    from citygeo.io import output_dir, write_json

    out = Path(out_dir)
    with output_dir(out, LOCATE_KIND, inputs) as tmp:
        predictions.to_parquet(tmp / "predictions.parquet", index=False)
        write_json(tmp / "metrics.json", metrics)
    return out


def summary_line(metrics: dict[str, Any]) -> str:
    keys = ("n", "within_1m", "within_5m", "xy_err_median_m", "yaw_err_median_deg", "ms_per_query")
    return json.dumps({k: metrics.get(k) for k in keys} | {"prior": {k: metrics.get("prior", {}).get(k)
                                                                       for k in keys}})
