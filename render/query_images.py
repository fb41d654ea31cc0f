"""Query images of any size and mode brought to a camera: masks binarized, label maps to roles, the fit.

A query from outside citygeo (``citygeo locate RUN --edges E --faces F`` or ``--labels L``) is an image of
any size. It is brought to the run's camera (``w x h``) in two steps, :class:`Fit`:

1. **aspect**: centred, to the camera's aspect ``w / h``. ``auto`` crops an image that is wider (columns
   off both sides) and pads one that is taller (columns of unknown pixels on both sides), so the whole
   height, with the skyline, is kept; ``crop`` and ``pad`` force either (cropping or padding rows where
   that is the side that differs). The horizontal field of view follows the columns kept:
   ``tan(fov' / 2) = tan(fov / 2) * W' / W`` for ``W'`` columns out of ``W`` (:meth:`Fit.fov`); rows change
   nothing horizontally. Pixels are square.
2. **size**: resampled to ``w x h`` by area: every camera pixel gets the share of each value over its
   footprint (Pillow's box filter). A mask pixel (faces, unknown) is set where at least half of its
   footprint is; an edge pixel where any of its footprint is an edge, the lines then thinned to one pixel
   (scikit-image's ``skeletonize``) so that an upscaled or thick line is drawn as a render draws it; a
   label map's role (:mod:`render.label_sets`) is the one with the largest share. An image already of the
   camera's size is used as it is.

**Binarizing** (:func:`binarize`) any PNG or JPEG mode: 1-bit as is; greyscale (8, 16 or 32-bit, float)
its values; RGB(A), palette and others their luminance (ITU-R 601, Pillow's ``L``), transparent pixels
dark (the value times the alpha). A pixel is set when its value is above half of the image's largest value
(0/1, 0/255, a 16-bit 0/65535 mask and a JPEG's ringing alike); an image without any positive value is
empty.

**Reading** (:func:`read_picture`, :func:`citygeo.images.read_image`'s bounded decoding): the size is read
from the header and an image over :data:`citygeo.images.MAX_PIXELS` is refused before anything is decoded;
the format is the file's real one (its magic bytes), PNG or JPEG. A label map must be a PNG (a JPEG changes
class ids).
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from citygeo.errors import CityGeoError
from citygeo.images import MAX_PIXELS, Picture, read_image, sniff
from render.label_sets import BUILDING, GROUND, ROLES, SKY, UNKNOWN

FITS = ("auto", "crop", "pad")
QUERY_FORMATS = ("png", "jpeg")


def _sniff(path: Path, what: str) -> str:
    try:
        with open(path, "rb") as f:
            head = f.read(16)
    except FileNotFoundError:
        raise CityGeoError(f"{what}: no such file") from None
    except OSError as exc:
        raise CityGeoError(f"{what}: cannot read ({exc.strerror or exc})") from None
    fmt = sniff(head)
    if fmt not in QUERY_FORMATS:
        raise CityGeoError(f"{what}: not a PNG or JPEG file")
    return fmt


def image_size(path: str | Path, what: str, max_pixels: int = MAX_PIXELS) -> tuple[int, int, str]:
    """(width, height, format) from the header alone; over ``max_pixels`` is refused."""
    from PIL import Image, UnidentifiedImageError

    p = Path(path)
    fmt = _sniff(p, what)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", Image.DecompressionBombWarning)  # refused below, by our own limit
            with Image.open(p, formats=[fmt.upper()]) as im:
                w, h = im.size
    except Image.DecompressionBombError as exc:
        raise CityGeoError(f"{what}: refused ({str(exc).split(',')[0]}; at most {max_pixels} pixels are "
                           "decoded)") from None
    except (UnidentifiedImageError, OSError, SyntaxError, ValueError) as exc:
        raise CityGeoError(f"{what}: not a readable {fmt.upper()} ({str(exc)[:120]})") from None
    if w * h > max_pixels or w < 1 or h < 1:
        raise CityGeoError(f"{what}: {w}x{h} pixels; refused (at most {max_pixels} pixels are decoded)")
    return w, h, fmt


def read_picture(path: str | Path, what: str, *, formats: tuple[str, ...] = QUERY_FORMATS,
                 max_pixels: int = MAX_PIXELS) -> Picture:
    """Decode a query image, PNG or JPEG by its magic bytes (see the module doc), through
    :func:`citygeo.images.read_image` (its size checked from the header before anything is decoded)."""
    fmt = _sniff(Path(path), what)
    if fmt not in formats:
        raise CityGeoError(f"{what}: a {fmt.upper()} file; expected a {' or '.join(f.upper() for f in formats)}"
                           + (" (lossy compression changes class ids)" if fmt == "jpeg" else ""))
    return read_image(path, what, formats=formats, max_pixels=max_pixels)


def luminance(pic: Picture) -> np.ndarray:
    """(h, w) float64 values of a picture of any mode (see the module doc: binarizing)."""
    from PIL import Image

    a, mode = pic.pixels, pic.mode
    if mode == "1":
        return a.astype(np.float64)
    if pic.rgba is not None:  # a palette image: its colours
        rgba = pic.rgba.astype(np.float64)
        return _luma(rgba[..., :3]) * rgba[..., 3] / 255.0
    if a.ndim == 2:
        return a.astype(np.float64)
    if a.ndim == 3 and a.shape[-1] in (2, 4):  # LA, RGBA: dark where transparent
        alpha = a[..., -1].astype(np.float64) / float(np.iinfo(a.dtype).max if a.dtype.kind in "ui" else 1.0)
        base = a[..., 0].astype(np.float64) if a.shape[-1] == 2 else _luma(a[..., :3].astype(np.float64))
        return base * alpha
    if a.ndim == 3 and a.shape[-1] == 3:
        if mode in ("RGB", "RGBX"):
            return _luma(a.astype(np.float64))
        return np.asarray(Image.fromarray(a, mode).convert("L")).astype(np.float64)  # YCbCr, LAB, HSV
    if a.ndim == 3:  # CMYK and other band layouts: Pillow's own conversion
        return np.asarray(Image.fromarray(a, mode).convert("L")).astype(np.float64)
    raise CityGeoError(f"a {mode} image of shape {a.shape}: not an image mode citygeo reads")


def _luma(rgb: np.ndarray) -> np.ndarray:
    return rgb[..., 0] * 0.299 + rgb[..., 1] * 0.587 + rgb[..., 2] * 0.114


def binarize(pic: Picture) -> np.ndarray:
    """(h, w) bool: set where the value is above half of the image's largest value (module doc)."""
    v = luminance(pic)
    top = float(np.nanmax(v)) if v.size else 0.0
    if not top > 0:
        return np.zeros(v.shape, bool)
    return v > top / 2


def label_ids(pic: Picture) -> np.ndarray:
    """Class ids (h, w) of a label map (a palette image's indices, a greyscale image's values), or its colours
    (h, w, 3) for an RGB(A) one."""
    a = pic.pixels
    if pic.mode in ("1",):
        return a.astype(np.int64)
    if a.ndim == 2:
        return a
    if a.ndim == 3 and a.shape[-1] == 2:  # LA: the grey values are the ids
        return a[..., 0]
    if a.ndim == 3 and a.shape[-1] in (3, 4) and pic.mode in ("RGB", "RGBA", "RGBX"):
        return a[..., :3]
    raise CityGeoError(f"a {pic.mode} label map: give class ids (a greyscale or palette PNG) or RGB colours")


# -- the fit ------------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class Fit:
    """How an image of ``source`` (width, height) is brought to a camera of ``target`` size: the
    ``region`` (x0, y0, x1, y1, in source pixels, integer; beyond the image where padded) that becomes the
    camera's image, and the ``mode`` that chose it (``none``, ``crop``, ``pad``)."""

    source: tuple[int, int]
    target: tuple[int, int]
    region: tuple[int, int, int, int]
    mode: str

    @property
    def scale(self) -> float:
        """Camera pixels per source pixel, horizontally."""
        return self.target[0] / (self.region[2] - self.region[0])

    def width_ratio(self) -> float:
        """Columns of the camera image over the source image's columns."""
        return (self.region[2] - self.region[0]) / self.source[0]

    def fov(self, source_fov_deg: float) -> float:
        """The camera's horizontal field of view of a source image with ``source_fov_deg``."""
        return float(np.degrees(2 * np.arctan(np.tan(np.radians(source_fov_deg) / 2) * self.width_ratio())))

    def source_fov(self, fov_deg: float) -> float:
        """The source image's horizontal field of view of a camera field of view (inverse of :meth:`fov`)."""
        return float(np.degrees(2 * np.arctan(np.tan(np.radians(fov_deg) / 2) / self.width_ratio())))

    def as_dict(self) -> dict[str, Any]:
        return {"source_size": list(self.source), "size": list(self.target), "fit": self.mode,
                "region": list(self.region)}


def plan_fit(source: tuple[int, int], target: tuple[int, int], how: str = "auto") -> Fit:
    """The :class:`Fit` of a ``source`` (W, H) image to a ``target`` (w, h) camera (see the module doc)."""
    if how not in FITS:
        raise CityGeoError(f"--fit {how!r}: use {', '.join(FITS)}")
    sw, sh = source
    tw, th = target
    a = tw / th
    if abs(sw / sh - a) * min(sw, sh) < 0.5:  # the same aspect to within half a pixel
        return Fit((sw, sh), (tw, th), (0, 0, sw, sh), "none")
    wider = sw / sh > a
    mode = ("crop" if wider else "pad") if how == "auto" else how
    if (mode == "crop") == wider:  # columns off, or columns added
        new_w = max(1, int(round(sh * a)))
        x0 = (sw - new_w) // 2
        return Fit((sw, sh), (tw, th), (x0, 0, x0 + new_w, sh), mode)
    new_h = max(1, int(round(sw / a)))  # rows off (crop a taller image) or added (pad a wider one)
    y0 = (sh - new_h) // 2
    return Fit((sw, sh), (tw, th), (0, y0, sw, y0 + new_h), mode)


def _region(a: np.ndarray, fit: Fit, fill: Any) -> tuple[np.ndarray, np.ndarray]:
    """The fit's region of ``a`` (h, w[, c]) and the (h', w') mask of pixels outside the source (padding)."""
    x0, y0, x1, y1 = fit.region
    sh, sw = a.shape[:2]
    out = np.full((y1 - y0, x1 - x0, *a.shape[2:]), fill, a.dtype)
    outside = np.ones((y1 - y0, x1 - x0), bool)
    cx0, cy0, cx1, cy1 = max(x0, 0), max(y0, 0), min(x1, sw), min(y1, sh)
    out[cy0 - y0:cy1 - y0, cx0 - x0:cx1 - x0] = a[cy0:cy1, cx0:cx1]
    outside[cy0 - y0:cy1 - y0, cx0 - x0:cx1 - x0] = False
    return out, outside


def area_shares(mask: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """(h, w) float32 share of each target pixel's footprint that is set in ``mask`` (box filter)."""
    from PIL import Image

    im = Image.fromarray(np.asarray(mask, np.float32), "F")
    return np.asarray(im.resize(size, Image.Resampling.BOX), np.float32)


def thin(edges: np.ndarray) -> np.ndarray:
    """Edge lines thinned to one pixel (scikit-image's ``skeletonize``)."""
    from skimage.morphology import skeletonize

    return skeletonize(np.asarray(edges, bool))


def fit_mask(mask: np.ndarray, fit: Fit, kind: str) -> tuple[np.ndarray, np.ndarray]:
    """A binary (h, w) ``mask`` brought to the fit's camera: ``kind`` ``edges`` (any share, thinned),
    otherwise at least half; returns the mask and the padded (unknown) pixels at the camera's size."""
    m, outside = _region(np.asarray(mask, bool), fit, False)
    size = fit.target
    if m.shape[::-1] == size:
        return m, outside
    pad = area_shares(outside, size) >= 0.5
    share = area_shares(m, size)
    out = thin(share > 0.001) if kind == "edges" else share >= 0.5
    return out & ~pad, pad


def fit_roles(roles: np.ndarray, fit: Fit) -> np.ndarray:
    """Role codes (h, w) brought to the fit's camera: the role with the largest share of each footprint;
    padding is unknown."""
    r, _ = _region(np.asarray(roles, np.uint8), fit, UNKNOWN)
    size = fit.target
    if r.shape[::-1] == size:
        return r
    shares = np.stack([area_shares(r == code, size) for code in range(len(ROLES))])
    return np.argmax(shares, axis=0).astype(np.uint8)  # ties: the lower code (unknown first)


def role_edges(roles: np.ndarray) -> np.ndarray:
    """Edges of a role map: a pixel whose right or lower neighbour has another role, both known (the
    building/sky, building/ground and ground/sky boundaries, drawn on their left/top side like a render's)."""
    r = np.asarray(roles)
    e = np.zeros(r.shape, bool)
    known = r != UNKNOWN
    e[:, :-1] |= (r[:, :-1] != r[:, 1:]) & known[:, :-1] & known[:, 1:]
    e[:-1, :] |= (r[:-1, :] != r[1:, :]) & known[:-1, :] & known[1:, :]
    return e


@dataclass
class QueryMasks:
    """A query at the camera's size: ``edges`` and ``faces`` (uint8 0/1), ``sky`` (None where not known:
    mask images) and ``unknown`` (None: nothing unknown), and how it was fitted."""

    edges: np.ndarray
    faces: np.ndarray
    sky: np.ndarray | None
    unknown: np.ndarray | None
    fit: Fit

    @property
    def kind(self) -> str:
        """``labels`` where it came from a label map (sky known), else ``lean``."""
        return "labels" if self.sky is not None else "lean"


def masks_from_roles(roles: np.ndarray, fit: Fit, extra_edges: np.ndarray | None = None) -> QueryMasks:
    """A label map's roles (source size) to a query (camera size): faces = building, edges = the role
    boundaries (plus ``extra_edges``, camera size, e.g. line segments), sky, unknown."""
    r = fit_roles(roles, fit)
    e = role_edges(r)
    if extra_edges is not None:
        e |= np.asarray(extra_edges, bool) & (r == BUILDING)
    unknown = r == UNKNOWN
    return QueryMasks(e.astype(np.uint8), (r == BUILDING).astype(np.uint8), (r == SKY).astype(np.uint8),
                      unknown.astype(np.uint8) if unknown.any() else None, fit)


def ground_share(roles: np.ndarray) -> float:
    return float(np.mean(np.asarray(roles) == GROUND))


def check_fov(fov_deg: float, what: str = "--fov") -> float:
    """A horizontal field of view in (0, 180) degrees."""
    if not (isinstance(fov_deg, int | float) and math.isfinite(fov_deg) and 0 < fov_deg < 180):
        raise CityGeoError(f"{what} {fov_deg}: must be between 0 and 180 degrees")
    return float(fov_deg)
