"""The pinhole camera of the lean images.

Conventions (those of the pose grid, :mod:`citygeo.grid`): position ``(x, y, z)`` in local AOI
coordinates, ``yaw`` counter-clockwise from east (the +x axis), ``pitch`` up positive, roll 0.
The camera frame has ``forward = (cos p cos y, cos p sin y, sin p)``, ``left = (-sin y, cos y, 0)`` and
``up = forward x left``. The image is ``width x height`` pixels with a *horizontal* field of view
``fov_deg``; rays go through pixel centres; row 0 is the top of the image, column 0 its left. A pixel's
depth is the range along its (unit) ray.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from citygeo.checks import check_pixels
from citygeo.errors import CityGeoError
from citygeo.settings import DEFAULT_FOV_DEG, DEFAULT_IMAGE_SIZE


@dataclass(frozen=True)
class Camera:
    """Image size and horizontal field of view (the defaults: :mod:`citygeo.settings`)."""

    width: int = DEFAULT_IMAGE_SIZE[0]
    height: int = DEFAULT_IMAGE_SIZE[1]
    fov_deg: float = DEFAULT_FOV_DEG

    def __post_init__(self) -> None:
        if self.width < 2 or self.height < 2:
            raise ValueError(f"image size {self.width}x{self.height}: both sides must be at least 2 pixels")
        if not 0 < self.fov_deg < 180:
            raise ValueError(f"field of view {self.fov_deg} deg: must be between 0 and 180")

    @property
    def pixels(self) -> int:
        return self.width * self.height

    @property
    def focal_px(self) -> float:
        """Focal length in pixels."""
        return (self.width / 2) / np.tan(np.radians(self.fov_deg) / 2)

    @property
    def vfov_deg(self) -> float:
        return float(np.degrees(2 * np.arctan((self.height / 2) / self.focal_px)))

    def local_directions(self) -> np.ndarray:
        """(h*w, 3) unit ray directions in the camera frame as (forward, left, up) components, row-major."""
        f = self.focal_px
        u = (np.arange(self.width) + 0.5 - self.width / 2) / f  # to the right
        v = (np.arange(self.height) + 0.5 - self.height / 2) / f  # downwards
        uu, vv = np.meshgrid(u, v)
        d = np.stack([np.ones_like(uu), -uu, -vv], axis=-1).reshape(-1, 3)
        return d / np.linalg.norm(d, axis=1, keepdims=True)

    def world_directions(self, yaw_deg: np.ndarray, pitch_deg: np.ndarray) -> np.ndarray:
        """(B, h, w, 3) unit world ray directions of B views."""
        rot = rotations(yaw_deg, pitch_deg)
        d = np.einsum("bij,pj->bpi", rot, self.local_directions())
        return d.reshape(len(rot), self.height, self.width, 3)


def rotations(yaw_deg: np.ndarray, pitch_deg: np.ndarray) -> np.ndarray:
    """(B, 3, 3) camera-to-world rotations whose columns are forward, left and up."""
    yaw = np.radians(np.atleast_1d(np.asarray(yaw_deg, np.float64)))
    pitch = np.radians(np.atleast_1d(np.asarray(pitch_deg, np.float64)))
    cy, sy, cp, sp = np.cos(yaw), np.sin(yaw), np.cos(pitch), np.sin(pitch)
    forward = np.stack([cy * cp, sy * cp, sp], axis=1)
    left = np.stack([-sy, cy, np.zeros_like(cy)], axis=1)
    up = np.cross(forward, left)
    return np.stack([forward, left, up], axis=2)


def parse_image_size_px(text: str) -> tuple[int, int]:
    """``WxH`` in pixels, e.g. ``160x120``."""
    try:
        w, h = (int(p) for p in text.lower().split("x"))
        Camera(w, h)
    except ValueError:
        raise CityGeoError(f"bad image size {text!r}: use WxH in pixels, e.g. 160x120") from None
    return check_pixels(w, h, f"image size {text!r}")
