"""One query from image files: masks or a label map of any size, the field of view, the fit to the run's camera.

``citygeo locate RUN`` with ``--edges E --faces F`` (binary masks of any PNG/JPEG mode) or ``--labels L
--label-set S`` (a segmenter's label map) builds a :class:`FileQuery` here:

* **the source field of view** (horizontal, of the image as given): ``--fov DEG``; or ``--photo IMG.jpg``'s
  EXIF (:mod:`render.exif`; the masks or label map are taken to cover the photo's whole view, and are first
  resampled to its aspect where a segmenter changed it); or, with ``--fov-range A:B``, searched; or else the
  run's camera's (said on stderr);
* **the fit** (:mod:`render.query_images`): centred crop or pad to the run's aspect, then resampled to its
  size; the field of view of the camera image follows the columns kept (``fov_deg`` of the fit), a searched
  range too, and an answer's is turned back into the source image's (``pred_fov_deg``);
* **the masks**: faces and edges (binarized), or from the label map faces = building, edges = the
  building/sky, building/ground and ground/sky boundaries, sky and unknown (left out of the score), plus
  with ``--lines`` the line segments a detector finds in ``--photo``'s pixels inside building regions
  (:mod:`render.lines`).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from citygeo.errors import CityGeoError
from render.exif import PhotoCamera, photo_camera
from render.label_sets import BUILDING, LabelSet, label_set, roles_of
from render.query_images import (
    Fit,
    QueryMasks,
    binarize,
    check_fov,
    fit_mask,
    fit_roles,
    label_ids,
    masks_from_roles,
    plan_fit,
    read_picture,
)

log = logging.getLogger("citygeo")
FOV_LIMITS = (10.0, 120.0)
"""``--fov-range A:B`` must lie inside this open interval (degrees)."""


def parse_fov_range(text: str | tuple[float, float]) -> tuple[float, float]:
    """A field-of-view range ``A:B`` in degrees, checked: ``FOV_LIMITS[0] < A < B < FOV_LIMITS[1]``.

    Parameters
    ----------
    text : str or (float, float)
        ``"A:B"`` (``--fov-range``) or the pair.

    Returns
    -------
    (float, float)
        The range's lower and upper horizontal field of view in degrees.

    Raises
    ------
    CityGeoError
        Not two numbers, or a range outside the limits.
    """
    lo_ok, hi_ok = FOV_LIMITS
    try:
        a, b = (float(v) for v in (text.split(":") if isinstance(text, str) else text))
    except (ValueError, TypeError):
        raise CityGeoError(f"--fov-range {text!r}: use A:B in degrees, e.g. 45:80") from None
    if not (np.isfinite(a) and np.isfinite(b) and lo_ok < a < b < hi_ok):
        raise CityGeoError(f"--fov-range {text}: must be A:B with {lo_ok:g} < A < B < {hi_ok:g} degrees "
                           "(a horizontal field of view)")
    return a, b


@dataclass
class FileQuery:
    """A query built from files: its masks at the camera's size and what the camera is known to be."""

    masks: QueryMasks
    source_fov_deg: float | None  # the image's horizontal field of view (None: searched or the run's)
    fov_source: str  # --fov, exif, run, searched
    fov_range: tuple[float, float] | None = None  # searched, of the camera image
    photo: PhotoCamera | None = None
    info: dict[str, Any] = field(default_factory=dict)

    @property
    def fit(self) -> Fit:
        return self.masks.fit

    def camera_fov(self, run_fov: float) -> float:
        """The camera image's horizontal field of view to render hypotheses with (the middle of a range)."""
        if self.fov_range is not None:
            return float(np.mean(self.fov_range))
        return self.fit.fov(self.source_fov_deg if self.source_fov_deg is not None else run_fov)


def _same_aspect(sizes: dict[str, tuple[int, int]]) -> None:
    items = list(sizes.items())
    (n0, (w0, h0)) = items[0]
    for n, (w, h) in items[1:]:
        if abs(w / h - w0 / h0) * min(w, h, w0, h0) > 1.0:
            raise CityGeoError(f"--{n} is {w}x{h}, --{n0} {w0}x{h0}: give images of the same view (one aspect)")


def _stretch(roles_or_mask: np.ndarray, aspect: float, kind: str) -> np.ndarray:
    """Resample an image (h, w) to the aspect ``aspect`` (w / h) keeping its width: a label map a
    segmenter squeezed back to its photo's shape."""
    h, w = roles_or_mask.shape
    new_h = max(1, int(round(w / aspect)))
    if new_h == h:
        return roles_or_mask
    stretch = Fit((w, h), (w, new_h), (0, 0, w, h), "stretch")
    if kind == "roles":
        return fit_roles(roles_or_mask, stretch)
    return fit_mask(roles_or_mask, stretch, kind)[0]


def build_query(*, camera_size: tuple[int, int], run_fov: float, edges: Path | None = None,
                faces: Path | None = None, labels: Path | None = None, label_set_name: str | None = None,
                photo: Path | None = None, fov: float | None = None, fov_range: str | None = None,
                fit: str = "auto", lines: bool = False) -> FileQuery:
    """One query from image files: its masks at the run's camera size and what is known of the camera.

    Parameters
    ----------
    camera_size : (int, int)
        The run's image size (w, h): the masks are fitted (cropped or padded) to its aspect and resized to it.
    run_fov : float
        The run's horizontal field of view in degrees (the default when neither ``fov`` nor the photo gives one).
    edges : Path, optional
        An edges mask (any size and mode; bright = edge).
    faces : Path, optional
        A faces mask (bright = building).
    labels : Path, optional
        A segmenter's label map (class ids, PNG) instead of the masks.
    label_set_name : str, optional
        The label map's classes (``cityscapes``, ``cityscapes-train``, ``ade20k``, ``mapillary`` or a MAP.toml).
    photo : Path, optional
        The photo: its EXIF gives the field of view (and with ``lines`` its pixels the extra edges).
    fov : float, optional
        The query image's horizontal field of view in degrees.
    fov_range : str, optional
        ``A:B``: the field of view is searched in this range instead.
    fit : {"auto", "crop", "pad"}
        To the run's aspect: auto crops a wider image and pads a taller one (padding is unknown).
    lines : bool
        Add the line segments detected in ``photo`` inside the building regions of ``labels`` to the edges.

    Returns
    -------
    FileQuery
        The masks (edges, faces, sky, unknown), the fit, the field of view and where it came from.

    Raises
    ------
    CityGeoError
        Conflicting or missing inputs, unreadable images, images of different aspects, no building pixel in a
        label map, an unknown label set, or a bad field of view.
    """
    if labels is not None and (edges is not None or faces is not None):
        raise CityGeoError("give either --labels (a label map) or --edges/--faces (masks), not both")
    if labels is None and label_set_name is not None:
        raise CityGeoError("--label-set goes with --labels L.png")
    if labels is not None and label_set_name is None:
        raise CityGeoError("--labels needs --label-set (cityscapes, cityscapes-train, ade20k, mapillary or "
                           "MAP.toml): which classes the ids are")
    if lines and (labels is None or photo is None):
        raise CityGeoError("--lines detects line segments in --photo's pixels inside the building regions of "
                           "--labels: give both")
    if sum(x is not None for x in (fov, fov_range)) > 1:
        raise CityGeoError("give either --fov or --fov-range, not both")
    rng = parse_fov_range(fov_range) if fov_range is not None else None
    cam = photo_camera(photo) if photo is not None and fov is None and rng is None else None
    ls: LabelSet | None = label_set(label_set_name) if labels is not None else None
    # the source images
    pics: dict[str, np.ndarray] = {}
    if labels is not None:
        pic = read_picture(labels, f"--labels {labels}", formats=("png",))
        pics["labels"] = roles_of(label_ids(pic), ls, f"--labels {labels}")
        if not (pics["labels"] == BUILDING).any():
            raise CityGeoError(f"--labels {labels}: no pixel of a building class of label set {ls.name!r} "
                               f"(ids {', '.join(map(str, ls.ids('building')))}); nothing to localize against")
    for name, path in (("edges", edges), ("faces", faces)):
        if path is not None:
            pics[name] = binarize(read_picture(path, f"--{name} {path}"))
    if not pics:
        raise CityGeoError("no query image: give --edges E.png --faces F.png, or --labels L.png --label-set S")
    sizes = {k: (v.shape[1], v.shape[0]) for k, v in pics.items()}
    _same_aspect(sizes)
    if cam is not None:  # masks of the photo's view, resampled to its aspect where they were squeezed
        aspect = cam.size[0] / cam.size[1]
        first = next(iter(sizes.values()))
        if abs(first[0] / first[1] - aspect) * min(first) > 1.0:
            log.warning("locate: the query images are %dx%d, the photo %dx%d: resampled to the photo's aspect",
                        first[0], first[1], *cam.size)
            pics = {k: _stretch(v, aspect, "roles" if k == "labels" else k) for k, v in pics.items()}
            sizes = {k: (v.shape[1], v.shape[0]) for k, v in pics.items()}
    fits = {k: plan_fit(v, camera_size, fit) for k, v in sizes.items()}  # one aspect: one field of view
    source = max(sizes.values())
    the_fit = fits[next(k for k, v in sizes.items() if v == source)]
    extra = None
    if lines:
        from render.lines import building_lines

        extra = building_lines(photo, pics["labels"] == BUILDING, the_fit)
    if "labels" in pics:
        masks = masks_from_roles(pics["labels"], the_fit, extra)
    else:
        e = f = None
        pad = None
        if "edges" in pics:
            e, pad = fit_mask(pics["edges"], fits["edges"], "edges")
        if "faces" in pics:
            f, pad = fit_mask(pics["faces"], fits["faces"], "faces")
        shape = (camera_size[1], camera_size[0])
        e = np.zeros(shape, bool) if e is None else e
        f = np.zeros(shape, bool) if f is None else f
        masks = QueryMasks(e.astype(np.uint8), f.astype(np.uint8), None,
                           pad.astype(np.uint8) if pad is not None and pad.any() else None, the_fit)
    if fov is not None:
        src_fov, how = check_fov(float(fov)), "--fov"
    elif rng is not None:
        src_fov, how = None, "searched"
    elif cam is not None:
        src_fov, how = cam.fov_deg, "exif"
    else:
        src_fov, how = None, "run"
        if the_fit.mode != "none" or source != camera_size:
            log.warning("locate: no --fov, --photo or --fov-range: the query image is taken to have the run's "
                        "field of view (%.1f deg across its width)", run_fov)
    fov_cam = None if rng is None else (the_fit.fov(rng[0]), the_fit.fov(rng[1]))
    q = FileQuery(masks, src_fov, how, fov_cam, cam, {"label_set": ls.name if ls else None})
    return q


def query_info(q: FileQuery, run_fov: float) -> dict[str, Any]:
    """What the single-query JSON states about the query image and its camera."""
    out: dict[str, Any] = {**q.fit.as_dict(), "kind": q.masks.kind, "fov_source": q.fov_source,
                           "unknown_share": 0.0 if q.masks.unknown is None else float(q.masks.unknown.mean())}
    if q.fov_range is None:
        src = q.source_fov_deg if q.source_fov_deg is not None else run_fov
        out["source_fov_deg"] = src
        out["fov_deg"] = q.fit.fov(src)
    else:
        out["fov_range_deg"] = [q.fit.source_fov(q.fov_range[0]), q.fit.source_fov(q.fov_range[1])]
        out["fov_range_fitted_deg"] = list(q.fov_range)
    if q.info.get("label_set"):
        out["label_set"] = q.info["label_set"]
    if q.photo is not None:
        out["exif"] = q.photo.as_dict()
    return out
