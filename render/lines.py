"""Line segments inside building regions of a photo: the facade and roof edges a label map does not give.

A segmentation gives the building silhouette; the edges between facades and along roof lines are in the
photo's pixels. :func:`building_lines` finds straight segments there with scikit-image (Canny edges,
then the probabilistic Hough transform), keeps those whose both ends lie inside the building region
(shrunk by ``INSET`` of the image width, so the silhouette is not drawn twice), and draws them at the
camera's size through the query's :class:`render.query_images.Fit`.

Why scikit-image: both steps are a few numpy-native calls; its wheels need only numpy, scipy, Pillow,
networkx (here already), imageio, tifffile and lazy-loader, where OpenCV's headless wheel bundles tens of
megabytes of native libraries for these two functions. Window frames and signs are straight too: the
segments are a hint for the lean score (``--score lean``), and the silhouette score ignores them.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from render.query_images import Fit, area_shares, luminance, read_picture

WORK_WIDTH = 640
"""The photo is searched at this width (or its own, if smaller)."""
MIN_LENGTH = 0.06
"""Shortest segment kept, as a share of the working width."""
INSET = 0.01


def detect_segments(grey: np.ndarray, min_length: float = MIN_LENGTH, seed: int = 0) -> np.ndarray:
    """(n, 4) segments x0, y0, x1, y1 (pixels) of a greyscale image (Canny, probabilistic Hough)."""
    from skimage.feature import canny
    from skimage.transform import probabilistic_hough_line

    g = np.asarray(grey, np.float64)
    span = float(g.max() - g.min())
    if span <= 0:
        return np.zeros((0, 4))
    edges = canny((g - g.min()) / span, sigma=1.5)
    length = max(5, int(round(min_length * g.shape[1])))
    segs = probabilistic_hough_line(edges, threshold=10, line_length=length, line_gap=3, rng=seed)
    return np.array([[a[0], a[1], b[0], b[1]] for a, b in segs], np.float64).reshape(-1, 4)


def building_lines(photo: str | Path, building: np.ndarray, fit: Fit) -> np.ndarray:
    """(h, w) bool at the camera's size: segments of ``photo`` inside ``building`` (a mask of the label map,
    which covers the photo's view), drawn through ``fit`` (label-map pixels to camera pixels)."""
    from PIL import Image
    from skimage.draw import line

    b = np.asarray(building, bool)
    lh, lw = b.shape
    grey = luminance(read_picture(photo, f"--photo {photo}"))
    work = (min(WORK_WIDTH, grey.shape[1]), max(1, int(round(min(WORK_WIDTH, grey.shape[1]) * lh / lw))))
    g = np.asarray(Image.fromarray(grey.astype(np.float32), "F").resize(work, Image.Resampling.BOX))
    inside = area_shares(b, work) >= 0.5
    k = max(1, int(round(INSET * work[0])))
    from scipy.ndimage import binary_erosion

    inside = binary_erosion(inside, iterations=k)
    segs = detect_segments(g)
    w, h = fit.target
    out = np.zeros((h, w), bool)
    x0, y0 = fit.region[0], fit.region[1]
    to_label = lw / work[0]  # working pixels to label-map pixels
    for sx, sy, ex, ey in segs:
        if not (inside[int(sy), int(sx)] and inside[int(ey), int(ex)]):
            continue
        pts = [((px + 0.5) * to_label - x0) * fit.scale - 0.5 for px in (sx, ex)]
        qts = [((py + 0.5) * to_label - y0) * fit.scale - 0.5 for py in (sy, ey)]
        rr, cc = line(int(round(qts[0])), int(round(pts[0])), int(round(qts[1])), int(round(pts[1])))
        ok = (rr >= 0) & (rr < h) & (cc >= 0) & (cc < w)
        out[rr[ok], cc[ok]] = True
    return out
