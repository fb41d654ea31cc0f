"""Pose ↔ regression label: ``(x, y, o1, o2, o3, o4)``.

Position: ``x' = (x - x0) / W``, ``y' = (y - y0) / H`` with the AOI's lower-left corner ``(x0, y0)`` and
size ``(W, H)`` (the paper's normalization by the area size, which lets position and orientation share
one unweighted loss).

Orientation, two encodings (``orientation`` in the training config):

``quaternion`` (default, the paper's label): the camera rotation ``R = Rz(yaw) · Ry(-pitch)`` (yaw
counter-clockwise from east about the vertical, pitch up positive, roll 0) as a unit quaternion
``(w, x, y, z) = (c1 c2, s1 s2, -c1 s2, s1 c2)`` with ``c1, s1 = cos, sin(yaw / 2)`` and
``c2, s2 = cos, sin(pitch / 2)``, put on the ``w >= 0`` hemisphere (negated when yaw is in (180, 360)).
That hemisphere choice makes the label jump at yaw 180° (``w`` passes through 0 and the other three
components change sign), so poses a few degrees apart have labels about 2 apart there, and a regressor
averages across the jump (a prototype's yaw errors near 180° were 2-5x larger).

``circle`` (continuous): ``(cos yaw, sin yaw, cos pitch, sin pitch)``. It is continuous and one-to-one
on the whole yaw circle, keeps the 6-output head and the same unweighted L2 loss, and measures yaw with
the chord of the full angle (about twice the quaternion's half-angle chord), which puts a 5° yaw step on
the same scale as a 10 m step in a 100 m AOI. We prefer it to a sign-free quaternion with a
``min(|q - q'|, |q + q'|)`` loss because it needs no special loss and the roll-free, 2-DoF orientation
has nothing to gain from the quaternion's generality.

Decoding normalizes the predicted 4-vector; a quaternion is decoded through its rotation matrix (the
camera's forward axis), which is the same for ``q`` and ``-q`` and ignores any roll the net predicts.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

from citygeo.errors import CityGeoError

ORIENTATIONS = ("quaternion", "circle")
LABEL_DIM = 6


def check_orientation(orientation: str) -> str:
    if orientation not in ORIENTATIONS:
        raise CityGeoError(f"unknown orientation target {orientation!r}; choose {' or '.join(ORIENTATIONS)}")
    return orientation


def yaw_pitch_to_quaternion(yaw_deg: np.ndarray, pitch_deg: np.ndarray, hemisphere: bool = True) -> np.ndarray:
    """Unit quaternions (w, x, y, z), shape (n, 4), of ``Rz(yaw) · Ry(-pitch)``; ``w >= 0`` if ``hemisphere``."""
    yaw = np.deg2rad(np.asarray(yaw_deg, np.float64) % 360.0)
    pitch = np.deg2rad(np.asarray(pitch_deg, np.float64))
    c1, s1 = np.cos(yaw / 2), np.sin(yaw / 2)
    c2, s2 = np.cos(pitch / 2), np.sin(pitch / 2)
    q = np.stack([c1 * c2, s1 * s2, -c1 * s2, s1 * c2], axis=-1)
    if hemisphere:
        # yaw in (180, 360) gives w < 0; decide by the angle, not the sign of a rounded w (exactly 180 stays)
        flip = np.asarray(yaw_deg, np.float64) % 360.0 > 180.0
        q[flip] *= -1.0
    return q


def quaternion_to_yaw_pitch(q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Yaw in [0, 360) and pitch in degrees of the camera's forward axis; ``q`` need not be unit or signed."""
    q = np.asarray(q, np.float64)
    q = q / np.maximum(np.linalg.norm(q, axis=-1, keepdims=True), 1e-12)
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    # first column of the rotation matrix: the forward (optical) axis
    fx = 1 - 2 * (y * y + z * z)
    fy = 2 * (x * y + w * z)
    fz = 2 * (x * z - w * y)
    yaw = np.rad2deg(np.arctan2(fy, fx)) % 360.0
    pitch = np.rad2deg(np.arctan2(fz, np.hypot(fx, fy)))
    return yaw, pitch


def encode_orientation(yaw_deg: np.ndarray, pitch_deg: np.ndarray, orientation: str = "quaternion") -> np.ndarray:
    """The 4-vector orientation target, shape (n, 4)."""
    check_orientation(orientation)
    if orientation == "quaternion":
        return yaw_pitch_to_quaternion(yaw_deg, pitch_deg)
    yaw, pitch = np.deg2rad(np.asarray(yaw_deg, np.float64)), np.deg2rad(np.asarray(pitch_deg, np.float64))
    return np.stack([np.cos(yaw), np.sin(yaw), np.cos(pitch), np.sin(pitch)], axis=-1)


def decode_orientation(o: np.ndarray, orientation: str = "quaternion") -> tuple[np.ndarray, np.ndarray]:
    """Yaw in [0, 360) and pitch, degrees, from predicted 4-vectors (n, 4)."""
    check_orientation(orientation)
    o = np.asarray(o, np.float64)
    if orientation == "quaternion":
        return quaternion_to_yaw_pitch(o)
    yaw = np.rad2deg(np.arctan2(o[:, 1], o[:, 0])) % 360.0
    pitch = np.rad2deg(np.arctan2(o[:, 3], o[:, 2]))
    return yaw, pitch


class LabelCodec:
    """Pose ↔ 6-vector label for one AOI (origin, size) and one orientation encoding."""

    def __init__(self, origin: Sequence[float], size: Sequence[float], orientation: str = "quaternion") -> None:
        self.origin = np.asarray(origin, np.float64)
        self.size = np.asarray(size, np.float64)
        if self.origin.shape != (2,) or self.size.shape != (2,) or np.any(self.size <= 0):
            raise CityGeoError(f"bad AOI frame: origin {list(origin)}, size {list(size)}")
        self.orientation = check_orientation(orientation)

    @classmethod
    def from_aoi(cls, aoi: dict[str, Any], orientation: str = "quaternion") -> LabelCodec:
        return cls(aoi["origin"], aoi["size"], orientation)

    def encode(self, x: np.ndarray, y: np.ndarray, yaw_deg: np.ndarray, pitch_deg: np.ndarray) -> np.ndarray:
        """Labels (n, 6) float32."""
        xy = (np.stack([np.asarray(x, np.float64), np.asarray(y, np.float64)], -1) - self.origin) / self.size
        o = encode_orientation(yaw_deg, pitch_deg, self.orientation)
        return np.concatenate([xy, o], axis=-1).astype(np.float32)

    def decode(self, label: np.ndarray) -> dict[str, np.ndarray]:
        """Predicted labels (n, 6) → ``x``, ``y`` (model CRS), ``yaw_deg`` in [0, 360), ``pitch_deg``."""
        label = np.asarray(label, np.float64).reshape(-1, LABEL_DIM)
        xy = label[:, :2] * self.size + self.origin
        yaw, pitch = decode_orientation(label[:, 2:], self.orientation)
        return {"x": xy[:, 0], "y": xy[:, 1], "yaw_deg": yaw, "pitch_deg": pitch}
