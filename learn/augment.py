"""On-the-fly training augmentation: the degradations of :mod:`render.corrupt` applied to network inputs.

``citygeo train --augment edge-drop=P,edge-add=P,occluders=K`` corrupts every training batch afresh
(edges dropped and added, ``K`` occluder rectangles in the lower half that clear faces, set the depth to
3 m and draw their outline as edges), so the network learns to answer from holes, noise and occluders as a
real photo's segmentation has them. Validation and monitoring views stay clean. The draw of a batch is
fixed by (seed, epoch, its first view, its size): a resumed run sees the same corruptions.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from citygeo.errors import CityGeoError
from render.corrupt import OCCLUDER_DEPTH_M, Corruption, corrupt_batch

KEYS = {"edge-drop": "edge_drop", "edge-add": "edge_add", "occluders": "occluders"}


def parse_augment(text: str | None) -> Corruption | None:
    """``edge-drop=0.2,edge-add=0.01,occluders=1`` → :class:`render.corrupt.Corruption` (None for none)."""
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
    spec = Corruption(**values)
    return None if spec.identity else spec


def augment_inputs(x: np.ndarray, channels: tuple[str, ...], spec: Corruption, rng: np.random.Generator,
                   depth_far: float = 500.0) -> np.ndarray:
    """Corrupt network inputs (B, C, h, w) float32 in place and return them (channels as in learn.data)."""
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

    def __init__(self, base: Any, spec: Corruption, channels: tuple[str, ...], seed: int,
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
