"""On-the-fly training augmentation: the degradations of :mod:`render.corrupt` applied to network inputs.

``citygeo train --augment edge-drop=P,edge-add=P,occluders=K`` corrupts every training batch afresh
(edges dropped and added, ``K`` occluder rectangles in the lower half that clear faces, set the depth to
3 m and draw their outline as edges), so the network learns to answer from holes, noise and occluders as a
real photo's segmentation has them. Validation and monitoring views stay clean. The draw of a batch is
fixed by (seed, epoch, its first view, its size): a resumed run sees the same corruptions.

``photo=P`` (beside or instead of the others) shows a share ``P`` of the training views as a photo's label map
would give them, through a random camera: a horizontal field of view in 40-90° (the render's resampled by
angle) and a roll up to ±10° (neither changes the pose label), then segmenter damage (a ragged skyline,
boundary noise, trees, cars and poles as unknown pixels; :func:`learn.descriptor_train.segmenter_damage`).
The edges become the building mask's boundary (a label map shows no edges between facades), unknown pixels
are neither edge nor face, and the depth, where the run has it, is warped alike (unknown: far).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from citygeo.errors import CityGeoError
from render.corrupt import OCCLUDER_DEPTH_M, Corruption, corrupt_batch

KEYS = {"edge-drop": "edge_drop", "edge-add": "edge_add", "occluders": "occluders", "photo": "photo"}
PHOTO_FOV = (40.0, 90.0)
PHOTO_ROLL = 10.0


@dataclass(frozen=True)
class PhotoAugment:
    """The corruptions (or None) and the share of views shown as a label map through a random camera."""

    corruption: Corruption | None
    photo: float


def parse_augment(text: str | None) -> Corruption | PhotoAugment | None:
    """``edge-drop=0.2,edge-add=0.01,occluders=1`` → :class:`render.corrupt.Corruption` (None for none);
    with ``photo=P`` a :class:`PhotoAugment`."""
    if text is None or str(text).strip() in ("", "none"):
        return None
    values: dict[str, Any] = {}
    for part in str(text).split(","):
        key, sep, val = part.strip().partition("=")
        if not sep or key not in KEYS:
            raise CityGeoError(f"--augment {text!r}: use KEY=VALUE pairs joined by commas, keys "
                               f"{', '.join(KEYS)} (e.g. edge-drop=0.2,edge-add=0.01,occluders=1)")
        try:
            values[KEYS[key]] = int(val) if key == "occluders" else float(val)
        except ValueError:
            raise CityGeoError(f"--augment {key}={val}: not a number") from None
    photo = float(values.pop("photo", 0.0))
    if not 0.0 <= photo <= 1.0:
        raise CityGeoError(f"--augment photo={photo}: a share of the views, in [0, 1]")
    spec = Corruption(**values)
    if photo > 0:
        return PhotoAugment(None if spec.identity else spec, photo)
    return None if spec.identity else spec


def photo_inputs(x: np.ndarray, channels: tuple[str, ...], share: float, rng: np.random.Generator) -> np.ndarray:
    """A share of network inputs (B, C, h, w) as label maps through random cameras, in place (see the module
    doc)."""
    from learn.descriptor import silhouette_edges
    from learn.descriptor_train import TrainSpec, segmenter_damage, warp_indices

    names = list(channels)
    if "faces" not in names:
        raise CityGeoError("--augment photo needs the faces channel in the run's input")
    pick = np.flatnonzero(rng.random(len(x)) < share)
    if not len(pick):
        return x
    n, h, w = len(pick), x.shape[2], x.shape[3]
    fov, roll = rng.uniform(*PHOTO_FOV, n), rng.uniform(-PHOTO_ROLL, PHOTO_ROLL, n)
    k, sy, sx, inside = warp_indices((n, h, w), 60.0, fov, roll, 0.0, 0.0)

    def warp(img: np.ndarray, fill: float) -> np.ndarray:
        out = np.full(img.shape, fill, img.dtype)
        out[inside] = img[k[inside], sy[inside], sx[inside]]
        return out

    b = warp(x[pick, names.index("faces")] > 0.5, False)
    known = inside.copy()
    segmenter_damage(b, known, TrainSpec(), rng)
    x[pick, names.index("faces")] = b
    if "edges" in names:
        x[pick, names.index("edges")] = silhouette_edges(b, known)
    if "depth" in names:
        d = warp(x[pick, names.index("depth")], 1.0)
        d[~known] = 1.0
        x[pick, names.index("depth")] = d
    return x


def augment_inputs(x: np.ndarray, channels: tuple[str, ...], spec: Corruption | PhotoAugment,
                   rng: np.random.Generator, depth_far: float = 500.0) -> np.ndarray:
    """Corrupt network inputs (B, C, h, w) float32 in place and return them (channels as in learn.data)."""
    if isinstance(spec, PhotoAugment):
        if spec.corruption is not None:
            x = augment_inputs(x, channels, spec.corruption, rng, depth_far)
        return photo_inputs(x, channels, spec.photo, rng)
    names = list(channels)
    if "edges" not in names:
        raise CityGeoError("--augment corrupts edges images; the run's input has none")
    e = x[:, names.index("edges")]
    f = x[:, names.index("faces")] if "faces" in names else None
    d = x[:, names.index("depth")] if "depth" in names else None
    e2, f2, d2 = corrupt_batch(e, f, d, spec, rng, edge_value=1.0,
                               depth_value=min(1.0, OCCLUDER_DEPTH_M / depth_far))
    x[:, names.index("edges")] = e2
    if f2 is not None:
        x[:, names.index("faces")] = f2
    if d2 is not None:
        x[:, names.index("depth")] = d2
    return x


class AugmentedViews:
    """A batch-indexed training dataset (``ds[idx] -> (x, y, i)``) whose images are corrupted per batch."""

    def __init__(self, base: Any, spec: Corruption | PhotoAugment, channels: tuple[str, ...], seed: int,
                 depth_far: float = 500.0) -> None:
        self.base, self.spec, self.channels = base, spec, tuple(channels)
        self.seed, self.depth_far = int(seed), float(depth_far)
        self.epoch = 0

    def __len__(self) -> int:
        return len(self.base)

    def __getitem__(self, idx: Any) -> Any:
        import torch

        x, y, i = self.base[idx]
        first = int(np.atleast_1d(np.asarray(idx))[0]) if np.size(idx) else 0
        rng = np.random.default_rng([self.seed, self.epoch, first, int(np.size(idx))])
        arr = x.numpy()
        single = arr.ndim == 3
        batch = arr[None] if single else arr
        batch = augment_inputs(np.array(batch, copy=True), self.channels, self.spec, rng, self.depth_far)
        return torch.from_numpy(batch[0] if single else batch), y, i
