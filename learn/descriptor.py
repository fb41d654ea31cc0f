"""A learned global descriptor of lean images: where a view was taken, as one unit vector.

**Input.** A view's ``edges`` and ``faces`` (0/1) at the descriptor's size (the index's view size, e.g.
40 x 30). A larger query (the index's camera, e.g. 80 x 60) is reduced by an integer factor first
(:func:`descriptor_input`: edges by max-pooling, so a line survives; faces by the block mean), the reduction
:mod:`learn.data` uses for network inputs. Depth is left out on purpose: a photo's segmentation has none.

**Network** (:class:`PlaceNet`, about 0.2 M parameters): four convolution + batch-norm + ReLU layers (a 4x4
stride-2 stem, then 3x3 with strides 2, 1, 2) take 30 x 40 to a 4 x 5 map; ``pool="flat"`` (default)
flattens it into a linear layer, so *where* in the view a corner or a roof line is stays in the
descriptor (lean images have no texture: the layout is the signal); ``pool="gem"`` is generalized-mean
pooling (Radenovic et al. 2018) with a learned exponent, order-less like NetVLAD. The output is
L2-normalized (``dim`` values, 128 by default): similarity is the dot product.

**Silhouette input** (``inputs="silhouette"``, the photo descriptor): three channels a label map gives as well
as a render: the building mask's boundary (between known pixels: building/sky and building/ground, no facet
edges between facades, which a segmentation never shows), the building mask, and the known mask (0 where the
pixel is unknown: a tree, a car, a pole, outside the photo). Trained with camera randomization and segmenter
damage (:mod:`learn.descriptor_train`'s ``photo``).

Training is :mod:`learn.descriptor_train`; the trained weights are a data-only checkpoint
(:mod:`learn.checkpoint`) holding the :class:`DescriptorSpec` beside them.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn
from torch.nn import functional

from citygeo.errors import CityGeoError
from learn.checkpoint import read_checkpoint_data, save_checkpoint
from learn.data import reduce_images, reduction_factor
from learn.datafiles import load_weights

POOLS = ("flat", "gem")
INPUTS = {"lean": 2, "silhouette": 3}
"""The input kinds and their channels: ``lean`` (edges, faces), ``silhouette`` (boundary, building, known)."""


@dataclass(frozen=True)
class DescriptorSpec:
    """The descriptor network's shape: input size (h, w), layer widths, output size and pooling."""

    hw: tuple[int, int] = (30, 40)
    widths: tuple[int, int, int, int] = (16, 32, 48, 64)
    dim: int = 128
    pool: str = "flat"
    inputs: str = "lean"

    def __post_init__(self) -> None:
        if self.inputs not in INPUTS:
            raise CityGeoError(f"descriptor inputs {self.inputs!r}: use {' or '.join(INPUTS)}")
        if self.pool not in POOLS:
            raise CityGeoError(f"descriptor pooling {self.pool!r}: use {' or '.join(POOLS)}")
        if min(self.hw) < 8:
            raise CityGeoError(f"descriptor input {self.hw[1]}x{self.hw[0]}: at least 8 pixels a side")

    def as_dict(self) -> dict[str, Any]:
        return {k: list(v) if isinstance(v, tuple) else v for k, v in asdict(self).items()}

    @staticmethod
    def from_dict(d: dict[str, Any]) -> DescriptorSpec:
        return DescriptorSpec(tuple(d["hw"]), tuple(d["widths"]), int(d["dim"]), str(d["pool"]),  # type: ignore
                              str(d.get("inputs", "lean")))


def _block(cin: int, cout: int, k: int, stride: int, pad: int) -> nn.Sequential:
    return nn.Sequential(nn.Conv2d(cin, cout, k, stride, pad, bias=False), nn.BatchNorm2d(cout), nn.ReLU(inplace=True))


def _out_size(n: int) -> int:
    n = (n + 2 - 4) // 2 + 1  # the 4x4 stride-2 stem
    for stride in (2, 1, 2):
        n = (n + 2 - 3) // stride + 1
    return n


class PlaceNet(nn.Module):
    """Lean images (B, 2, h, w) → unit descriptors (B, dim) (see the module doc)."""

    def __init__(self, spec: DescriptorSpec) -> None:
        super().__init__()
        c = spec.widths
        self.spec = spec
        self.body = nn.Sequential(_block(INPUTS[spec.inputs], c[0], 4, 2, 1), _block(c[0], c[1], 3, 2, 1),
                                  _block(c[1], c[2], 3, 1, 1), _block(c[2], c[3], 3, 2, 1))
        if spec.pool == "flat":
            self.head = nn.Linear(c[3] * _out_size(spec.hw[0]) * _out_size(spec.hw[1]), spec.dim)
        else:
            self.gem_p = nn.Parameter(torch.tensor(3.0))
            self.head = nn.Linear(c[3], spec.dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        z = self.body(x)
        if self.spec.pool == "flat":
            z = z.flatten(1)
        else:
            p = self.gem_p.clamp(min=1.0)
            z = z.clamp(min=1e-6).pow(p).mean(dim=(2, 3)).pow(1.0 / p)
        return functional.normalize(self.head(z), dim=1)


def descriptor_input(edges: np.ndarray, faces: np.ndarray, hw: tuple[int, int]) -> np.ndarray:
    """The network input (n, 2, h, w) float32 of (n, H, W) edges and faces (0/1) at an integer multiple of
    ``hw`` (see the module doc)."""
    edges, faces = np.asarray(edges), np.asarray(faces)
    if edges.ndim == 2:
        edges, faces = edges[None], faces[None]
    n, big_h, big_w = edges.shape
    h, w = hw
    try:
        f = reduction_factor((big_w, big_h), (w, h))
    except CityGeoError:
        raise CityGeoError(f"query images {big_w}x{big_h}: the index's descriptor needs {w}x{h} or an integer "
                           "multiple of it") from None
    x = np.empty((n, 2, h, w), np.float32)
    x[:, 0] = reduce_images(edges.astype(np.uint8, copy=False), "edges", f) > 0
    faces_r = reduce_images(faces.astype(np.uint8, copy=False), "faces", f)
    x[:, 1] = faces_r / (255.0 if f > 1 else 1.0)
    return x


def silhouette_edges(building: np.ndarray, known: np.ndarray | None = None) -> np.ndarray:
    """(n, h, w) bool: pixels whose right or lower neighbour is on the other side of the building mask, both
    known (drawn on the left/top side, as a render's edges)."""
    b = np.asarray(building) > 0
    k = np.ones_like(b) if known is None else np.asarray(known) > 0
    e = np.zeros_like(b)
    e[..., :, :-1] |= (b[..., :, :-1] != b[..., :, 1:]) & k[..., :, :-1] & k[..., :, 1:]
    e[..., :-1, :] |= (b[..., :-1, :] != b[..., 1:, :]) & k[..., :-1, :] & k[..., 1:, :]
    return e


def silhouette_input(building: np.ndarray, unknown: np.ndarray | None, hw: tuple[int, int]) -> np.ndarray:
    """The silhouette network input (n, 3, h, w) float32 of (n, H, W) building and unknown masks (0/1) at an
    integer multiple of ``hw``: boundary (max-pooled), building and known (block means)."""
    b = np.asarray(building)
    if b.ndim == 2:
        b = b[None]
        unknown = None if unknown is None else np.asarray(unknown)[None]
    n, big_h, big_w = b.shape
    h, w = hw
    f = big_h // h
    if f < 1 or big_h != f * h or big_w != f * w:
        raise CityGeoError(f"query images {big_w}x{big_h}: the index's descriptor needs {w}x{h} or an integer "
                           "multiple of it")
    b = (b > 0) & (True if unknown is None else ~(np.asarray(unknown) > 0))
    known = np.ones_like(b) if unknown is None else ~(np.asarray(unknown) > 0)
    x = np.empty((n, 3, h, w), np.float32)
    x[:, 0] = reduce_images(silhouette_edges(b, known).astype(np.uint8), "edges", f) > 0
    scale = 255.0 if f > 1 else 1.0
    x[:, 1] = reduce_images(b.astype(np.uint8), "faces", f) / scale
    x[:, 2] = reduce_images(known.astype(np.uint8), "faces", f) / scale
    return x


def describe(model: PlaceNet, inputs: np.ndarray, batch: int = 4096) -> np.ndarray:
    """Descriptors (n, dim) float32 of network inputs (n, c, h, w)."""
    model.eval()
    out = []
    with torch.inference_mode():
        for s in range(0, len(inputs), batch):
            out.append(model(torch.from_numpy(np.ascontiguousarray(inputs[s:s + batch]))).numpy())
    return np.concatenate(out) if out else np.zeros((0, model.spec.dim), np.float32)


def save_descriptor(model: PlaceNet, path: str | Path, extra: dict[str, Any] | None = None) -> None:
    """The trained network as a data-only checkpoint (its spec beside the weights)."""
    save_checkpoint({"format": "citygeo-descriptor", "arch": "placenet", "spec": model.spec.as_dict(),
                     "model": model.state_dict(), **(extra or {})}, path)


def load_descriptor(path: str | Path) -> tuple[PlaceNet, dict[str, Any]]:
    """The network of :func:`save_descriptor` (eval mode) and the checkpoint's other keys; a damaged or
    foreign file is one :class:`CityGeoError` naming it."""
    ckpt = read_checkpoint_data(path)
    if not isinstance(ckpt, dict) or ckpt.get("format") != "citygeo-descriptor":
        raise CityGeoError(f"{path}: not a citygeo descriptor checkpoint")
    weights = ckpt.get("model")
    if not isinstance(weights, dict) or not all(isinstance(v, torch.Tensor) for v in weights.values()):
        raise CityGeoError(f"{path}: a damaged descriptor checkpoint (its weights are not tensors)")
    try:
        spec = DescriptorSpec.from_dict(ckpt["spec"])
        model = PlaceNet(spec)
    except (KeyError, TypeError, ValueError, RuntimeError) as exc:
        raise CityGeoError(f"{path}: a damaged descriptor checkpoint (spec: {str(exc)[:120]})") from None
    bad = [k for k, v in weights.items() if v.is_floating_point() and not bool(torch.isfinite(v).all())]
    if bad:
        raise CityGeoError(f"{path}: a damaged descriptor checkpoint (weights that are not finite: "
                           f"{', '.join(bad[:3])}{' and more' if len(bad) > 3 else ''})")
    load_weights(model, weights, path)
    model.eval()
    return model, {k: v for k, v in ckpt.items() if k != "model"}
