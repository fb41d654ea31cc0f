"""Training the place descriptor (:mod:`learn.descriptor`) on an index's own renders.

**Pairs.** A batch holds ``batch`` anchor views in ``groups`` groups; each group's anchors are drawn from
one disc of ``group_radius_m`` around a random view, so the other places in a batch are often nearby
streets (hard negatives), not only far ones. Each anchor's *positive* is a view of the same place seen a
little differently: a grid neighbour (up to one step in x and y, the same yaw, up to one pitch step;
the anchor itself where the neighbour is not a valid view). Both views of a pair are then augmented
independently:

* a horizontal shift of up to ``shift_px[0]`` pixels and a vertical one of up to ``shift_px[1]`` (the
  uncovered border is empty): a small yaw and pitch change, which the grid cannot give between its
  steps;
* with probability ``1 - clean_share`` the ``--augment`` corruptions of :mod:`render.corrupt`, each
  strength drawn uniformly up to ``corrupt``'s (edge drop, edge add, up to ``occluders`` occluders), as a
  photo's segmentation degrades a view, so that a corrupted query still retrieves its place.

**Photo mode** (``photo``, for the silhouette descriptor, :mod:`learn.descriptor`): instead of the above, each
view's building mask is seen through a random query camera and damaged as a segmenter would: a horizontal
field of view uniform in ``fov_range`` (the render's ``view_fov_deg`` resampled by angle: narrower is a crop,
wider leaves an unknown border), a roll up to ``roll_deg`` and a pitch and yaw change up to ``tilt_deg`` and
``shift_deg`` (all about the image centre, nearest pixel); then a ragged skyline (each column's top moved up or
down a pixel), boundary noise (pixels next to the boundary flipped with probability ``boundary_noise``), up to
``trees`` trees, ``occluders`` cars and ``poles`` poles as unknown pixels. ``clean_share`` of the views keep
the render's camera and no damage. (The camera height is not randomized: that needs renders, not warps.)

**Loss.** InfoNCE (van den Oord et al. 2018), symmetric: each anchor must pick its positive among the
batch's positives by cosine similarity at temperature ``temperature``. Pairs that are near each other
(within ``near_m`` metres and ``near_deg`` of yaw) but not each other's positives are left out of the
denominator: they are the same place, not negatives.

**Schedule and resume.** AdamW with a warm-up and a cosine decay over ``steps``; a checkpoint
(``train_state.pt``: weights, optimizer, step) every ``save_every`` steps, so a killed run resumes at the
last one. Every batch's draw is fixed by ``(seed, step)``: a resumed run sees the same batches.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from scipy.spatial import cKDTree
from torch.nn import functional

from citygeo.angles import angle_diff_deg
from citygeo.errors import CityGeoError
from citygeo.settings import DEFAULT_FOV_DEG
from learn.checkpoint import read_checkpoint_data, save_checkpoint
from learn.datafiles import load_weights
from learn.descriptor import DescriptorSpec, PlaceNet
from render.corrupt import Corruption, corrupt_batch

TRAIN_STATE = "train_state.pt"


@dataclass
class TrainSpec:
    """The descriptor's training settings (see the module doc)."""

    steps: int = 2000
    batch: int = 256
    groups: int = 32
    group_radius_m: float = 30.0
    lr: float = 2e-3
    weight_decay: float = 1e-4
    warmup: int = 100
    temperature: float = 0.05
    clean_share: float = 0.3
    corrupt: tuple[float, float, int] = (0.35, 0.05, 2)  # up to: edge drop, edge add, occluders
    shift_px: tuple[int, int] = (8, 2)
    near_m: float = 7.6
    near_deg: float = 31.0
    save_every: int = 200
    seed: int = 0
    photo: bool = False
    view_fov_deg: float = DEFAULT_FOV_DEG
    fov_range: tuple[float, float] = (40.0, 90.0)
    roll_deg: float = 10.0
    tilt_deg: float = 5.0
    shift_deg: float = 10.0
    boundary_noise: float = 0.05
    trees: int = 2
    occluders: int = 2
    poles: int = 2

    def as_dict(self) -> dict[str, Any]:
        return {k: list(v) if isinstance(v, tuple) else v for k, v in asdict(self).items()}


@dataclass
class TrainViews:
    """The training views in memory: edges and faces (n, h, w) uint8, poses and grid cells."""

    edges: np.ndarray
    faces: np.ndarray
    x: np.ndarray
    y: np.ndarray
    yaw: np.ndarray
    pitch: np.ndarray
    cell: np.ndarray  # (n, 4) int64: ix, iy, iyaw, ipitch on the index's grid
    lookup: dict[tuple[int, int, int, int], int] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if not self.lookup:
            self.lookup = {tuple(c): i for i, c in enumerate(self.cell.tolist())}

    def __len__(self) -> int:
        return len(self.x)


def _shift(img: np.ndarray, dx: int, dy: int) -> np.ndarray:
    out = np.zeros_like(img)
    h, w = img.shape
    src_x, dst_x = (slice(0, w - dx), slice(dx, w)) if dx >= 0 else (slice(-dx, w), slice(0, w + dx))
    src_y, dst_y = (slice(0, h - dy), slice(dy, h)) if dy >= 0 else (slice(-dy, h), slice(0, h + dy))
    out[dst_y, dst_x] = img[src_y, src_x]
    return out


def warp_camera(mask: np.ndarray, view_fov: float, fov: Any, roll_deg: Any, pitch_deg: Any,
                yaw_deg: Any) -> tuple[np.ndarray, np.ndarray]:
    """Masks (h, w) or (n, h, w) as cameras of field of view ``fov`` rolled and turned about the view's centre
    would see them (nearest pixel; the camera values scalars or (n,)); returns them and the known masks
    (False where the ray leaves the view)."""
    m = np.asarray(mask) > 0
    one = m.ndim == 2
    m = m[None] if one else m
    k, sy, sx, inside = warp_indices(m.shape, view_fov, fov, roll_deg, pitch_deg, yaw_deg)
    out = np.zeros(m.shape, bool)
    out[inside] = m[k[inside], sy[inside], sx[inside]]
    return (out[0], inside[0]) if one else (out, inside)


def warp_indices(shape: tuple[int, int, int], view_fov: float, fov: Any, roll_deg: Any, pitch_deg: Any,
                 yaw_deg: Any) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The source view, row and column of every pixel of (n, h, w) warped views (:func:`warp_camera`), and
    whether it lies inside the source."""
    n, h, w = shape

    def col(x: Any) -> np.ndarray:
        return np.broadcast_to(np.asarray(x, np.float64), (n,))[:, None, None]

    f_src = (w / 2) / math.tan(math.radians(view_fov) / 2)
    scale = f_src / ((w / 2) / np.tan(np.radians(col(fov)) / 2))
    v, u = np.mgrid[0:h, 0:w] + 0.5
    u, v = (u - w / 2)[None], (v - h / 2)[None]
    r = np.radians(col(roll_deg))
    cr, sr = np.cos(r), np.sin(r)
    us = (cr * u - sr * v) * scale + f_src * np.tan(np.radians(col(yaw_deg))) + w / 2
    vs = (sr * u + cr * v) * scale - f_src * np.tan(np.radians(col(pitch_deg))) + h / 2
    sx, sy = np.floor(us).astype(np.int64), np.floor(vs).astype(np.int64)
    inside = (sx >= 0) & (sx < w) & (sy >= 0) & (sy < h)
    k = np.broadcast_to(np.arange(n)[:, None, None], inside.shape)
    return k, sy, sx, inside


def segmenter_damage(b: np.ndarray, known: np.ndarray, spec: TrainSpec, rng: np.random.Generator) -> None:
    """Damage views' (n, h, w) building and known masks in place as a segmenter would (see the module doc)."""
    from learn.descriptor import silhouette_edges
    from render.degrade import tree_mask

    n, h, w = b.shape
    rows = np.arange(h)[None, :, None]
    has = b.any(axis=1, keepdims=True)
    top = np.argmax(b, axis=1)[:, None, :]  # a ragged skyline: each column's top a pixel up or down
    moved = top + rng.integers(-1, 2, top.shape)
    grow = has & (rows >= moved) & (rows < top)
    shrink = has & (rows >= top) & (rows < moved)
    b |= grow & known
    b &= ~shrink
    edge = silhouette_edges(b, known)
    near = edge.copy()
    near[:, 1:] |= edge[:, :-1]
    near[:, :, 1:] |= edge[:, :, :-1]
    b ^= near & (rng.random(b.shape) < spec.boundary_noise)
    hidden = np.zeros_like(b)
    for i in range(n):
        for _ in range(int(rng.integers(0, spec.trees + 1))):
            hidden[i] |= tree_mask((h, w), rng)
        for _ in range(int(rng.integers(0, spec.occluders + 1))):  # cars: boxes in the lower half
            rw, rh = int(rng.uniform(0.1, 0.35) * w) + 1, int(rng.uniform(0.1, 0.3) * h) + 1
            x0, y0 = int(rng.integers(0, max(1, w - rw))), int(rng.integers(h // 2, max(h // 2 + 1, h - rh)))
            hidden[i, y0:y0 + rh, x0:x0 + rw] = True
        for _ in range(int(rng.integers(0, spec.poles + 1))):  # poles: a thin column from the ground up
            c, t = int(rng.integers(0, w)), int(rng.uniform(0.0, 0.6) * h)
            hidden[i, t:, c] = True
    b &= ~hidden
    known &= ~hidden


def photo_views(views: TrainViews, rows: np.ndarray, spec: TrainSpec, rng: np.random.Generator) -> np.ndarray:
    """Silhouette inputs (n, 3, h, w) of ``rows`` through random cameras, damaged (see the module doc)."""
    from learn.descriptor import silhouette_input

    faces = views.faces[rows]
    n, h, w = faces.shape
    photo = rng.random(n) >= spec.clean_share
    fov = np.where(photo, rng.uniform(*spec.fov_range, n), spec.view_fov_deg)
    roll = np.where(photo, rng.uniform(-spec.roll_deg, spec.roll_deg, n), 0.0)
    tilt = np.where(photo, rng.uniform(-1, 1, n) * spec.tilt_deg, 0.0)
    yaw = rng.uniform(-1, 1, n) * spec.shift_deg
    b, known = warp_camera(faces, spec.view_fov_deg, fov, roll, tilt, yaw)
    if photo.any():
        bp, kp = b[photo], known[photo]
        segmenter_damage(bp, kp, spec, rng)
        b[photo], known[photo] = bp, kp
    return silhouette_input(b, ~known, (h, w))


def augment_views(views: TrainViews, rows: np.ndarray, spec: TrainSpec, rng: np.random.Generator) -> np.ndarray:
    """Network inputs (n, 2, h, w) of ``rows``, shifted and corrupted (see the module doc; photo mode:
    :func:`photo_views`)."""
    if spec.photo:
        return photo_views(views, rows, spec, rng)
    e = views.edges[rows].astype(np.float32)
    f = views.faces[rows].astype(np.float32)
    sx, sy = spec.shift_px
    drop, add, occ = spec.corrupt
    for i in range(len(rows)):
        dx, dy = int(rng.integers(-sx, sx + 1)), int(rng.integers(-sy, sy + 1))
        if dx or dy:
            e[i], f[i] = _shift(e[i], dx, dy), _shift(f[i], dx, dy)
        if rng.random() >= spec.clean_share:
            c = Corruption(float(rng.uniform(0, drop)), float(rng.uniform(0, add)), int(rng.integers(0, occ + 1)))
            ce, cf, _ = corrupt_batch(e[i:i + 1], f[i:i + 1], None, c, rng, edge_value=1.0)
            e[i], f[i] = ce[0], cf[0]
    return np.stack([e, f], axis=1)


class PairSampler:
    """Anchor and positive rows of a batch (see the module doc)."""

    def __init__(self, views: TrainViews, spec: TrainSpec) -> None:
        self.views, self.spec = views, spec
        self.tree = cKDTree(np.stack([views.x, views.y], axis=1))

    def __call__(self, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        v, s = self.views, self.spec
        groups = max(1, min(s.groups, s.batch))
        per = -(-s.batch // groups)
        anchors = []
        for c in rng.integers(0, len(v), groups):
            near = self.tree.query_ball_point([v.x[c], v.y[c]], s.group_radius_m)
            anchors.append(rng.choice(near, per, replace=len(near) < per))
        a = np.concatenate(anchors)[:s.batch]
        off = rng.integers(-1, 2, (len(a), 3))
        cells = v.cell[a].copy()
        cells[:, 0] += off[:, 0]
        cells[:, 1] += off[:, 1]
        cells[:, 3] += off[:, 2]
        p = np.array([v.lookup.get(tuple(c), -1) for c in cells.tolist()], np.int64)
        return a, np.where(p < 0, a, p)


def info_nce(za: torch.Tensor, zp: torch.Tensor, neutral: torch.Tensor, temperature: float) -> torch.Tensor:
    """Symmetric InfoNCE of anchors ``za`` against positives ``zp`` (unit rows); ``neutral`` (B, B) pairs
    are left out of the denominators."""
    sim = (za @ zp.T / temperature).masked_fill(neutral, -1e4)
    labels = torch.arange(len(za))
    return (functional.cross_entropy(sim, labels) + functional.cross_entropy(sim.T, labels)) / 2


def _lr(step: int, spec: TrainSpec) -> float:
    if step < spec.warmup:
        return spec.lr * (step + 1) / spec.warmup
    t = (step - spec.warmup) / max(1, spec.steps - spec.warmup)
    return spec.lr * 0.5 * (1 + math.cos(math.pi * min(1.0, t)))


def train_descriptor(views: TrainViews, out_dir: str | Path, desc: DescriptorSpec, spec: TrainSpec, *,
                     progress: bool = False, on_step: Callable[[int], None] | None = None
                     ) -> tuple[PlaceNet, dict[str, Any]]:
    """Train a :class:`learn.descriptor.PlaceNet` on ``views`` (resuming from ``out_dir/train_state.pt``);
    returns it and its training record (steps, seconds, loss per saved step, pairs seen)."""
    if len(views) < 2 * spec.batch // max(1, spec.groups) or len(views) < 16:
        raise CityGeoError(f"only {len(views)} valid views to train the descriptor on; index a larger area or "
                           "a finer grid")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    torch.manual_seed(spec.seed)
    model = PlaceNet(desc)
    opt = torch.optim.AdamW(model.parameters(), spec.lr, weight_decay=spec.weight_decay)
    state_path = out / TRAIN_STATE
    step, history, seconds = 0, [], 0.0
    if state_path.is_file():
        st = read_checkpoint_data(state_path)
        if not isinstance(st, dict) or not {"model", "opt", "step", "history", "seconds"} <= set(st):
            raise CityGeoError(f"{state_path}: a damaged descriptor training state; remove it to train afresh")
        if st.get("spec") == spec.as_dict() and st.get("desc") == desc.as_dict():
            load_weights(model, st["model"], state_path)
            opt.load_state_dict(st["opt"])
            step, history, seconds = int(st["step"]), list(st["history"]), float(st["seconds"])
    sampler = PairSampler(views, spec)
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=spec.steps, initial=step, desc="descriptor", unit="step", leave=False, disable=None)
    model.train()
    t0, losses = time.perf_counter(), []
    try:
        while step < spec.steps:
            rng = np.random.default_rng([spec.seed, step])
            a, p = sampler(rng)
            x = torch.from_numpy(np.concatenate([augment_views(views, a, spec, rng),
                                                 augment_views(views, p, spec, rng)]))
            za, zp = model(x).chunk(2)
            dxy = np.hypot(views.x[a][:, None] - views.x[p][None], views.y[a][:, None] - views.y[p][None])
            dyaw = angle_diff_deg(views.yaw[a][:, None], views.yaw[p][None])
            neutral = torch.from_numpy((dxy < spec.near_m) & (dyaw < spec.near_deg))
            neutral.fill_diagonal_(False)
            loss = info_nce(za, zp, neutral, spec.temperature)
            for g in opt.param_groups:
                g["lr"] = _lr(step, spec)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            losses.append(float(loss.detach()))
            step += 1
            if bar is not None:
                bar.update()
                bar.set_postfix(loss=f"{np.mean(losses[-20:]):.3f}")
            if step % spec.save_every == 0 or step == spec.steps:
                history.append({"step": step, "loss": float(np.mean(losses))})
                losses = []
                seconds += time.perf_counter() - t0
                t0 = time.perf_counter()
                save_checkpoint({"arch": "placenet", "spec": spec.as_dict(), "desc": desc.as_dict(),
                                 "model": model.state_dict(), "opt": opt.state_dict(), "step": step,
                                 "history": history, "seconds": seconds}, state_path)
            if on_step is not None:
                on_step(step)
    finally:
        if bar is not None:
            bar.close()
    model.eval()
    return model, {"steps": step, "seconds": round(seconds, 3), "history": history,
                   "pairs": int(step * spec.batch), "train": spec.as_dict(), "views": len(views)}
