"""The pinhole camera of the lean images, its roll and lens distortion, and batches of camera poses.

Conventions (those of the pose grid, :mod:`citygeo.grid`): position ``(x, y, z)`` in local AOI
coordinates, ``yaw`` counter-clockwise from east (the +x axis), ``pitch`` up positive, ``roll`` about the
viewing direction (0 on the grid). The camera frame has ``forward = (cos p cos y, cos p sin y, sin p)``,
``left = (-sin y, cos y, 0)`` and ``up = forward x left`` at roll 0; a positive roll turns ``left`` and
``up`` right-handedly about ``forward``: the camera's up tilts to its right (clockwise as the photographer
sees it), so the scene turns counter-clockwise in the image. The image is ``width x height`` pixels with a
*horizontal* field of view ``fov_deg``; rays go through pixel centres; row 0 is the top of the image,
column 0 its left. A pixel's depth is the range along its (unit) ray.

**Radial distortion** (``k1``, the first Brown-Conrady coefficient, as OpenCV's ``k1``): a ray with pinhole
image coordinates ``(x, y)`` (right and down, divided by the forward component) appears at ``(x, y) * (1 +
k1 r^2)``, ``r^2 = x^2 + y^2``. The focal length comes from ``fov_deg`` before distortion; each pixel
centre's ray is found by inverting the model (8 Newton steps on the radius, to machine precision within
the allowed range). ``k1 < 0`` (barrel) folds back beyond the radius ``1 / sqrt(-3 k1)``: the image
corner must lie within ``LENS_FOLD_MARGIN`` of the largest radius the model reaches.

:class:`CameraPoses` is what a tracer launches: per view the local origin and the camera-to-world
rotation (roll included) and, optionally, a field of view and ``k1`` of its own. Pose arrays with named
columns become one with :meth:`CameraPoses.from_array` (columns :data:`POSE_ARRAY_COLUMNS`, in that
order: the localizer's ``x, y, yaw, pitch, z`` then ``roll_deg``, ``fov_deg``, ``k1``) or
:meth:`CameraPoses.from_table` (columns by name).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from citygeo.checks import check_pixels
from citygeo.errors import CityGeoError
from citygeo.settings import DEFAULT_FOV_DEG, DEFAULT_IMAGE_SIZE

POSE_ARRAY_COLUMNS = ("x", "y", "yaw_deg", "pitch_deg", "z", "roll_deg", "fov_deg", "k1")
"""Column order of a pose array (n, 5 to 8): x, y in the model CRS, degrees, z = height above the ground."""
UNDISTORT_STEPS = 8
LENS_FOLD_MARGIN = 0.9


@dataclass(frozen=True)
class Camera:
    """Image size, horizontal field of view and radial distortion ``k1`` (0: a pinhole; the defaults:
    :mod:`citygeo.settings`)."""

    width: int = DEFAULT_IMAGE_SIZE[0]
    height: int = DEFAULT_IMAGE_SIZE[1]
    fov_deg: float = DEFAULT_FOV_DEG
    k1: float = 0.0

    def __post_init__(self) -> None:
        if self.width < 2 or self.height < 2:
            raise ValueError(f"image size {self.width}x{self.height}: both sides must be at least 2 pixels")
        if not 0 < self.fov_deg < 180:
            raise ValueError(f"field of view {self.fov_deg} deg: must be between 0 and 180")
        bad = lens_problem(self, np.array([self.fov_deg]), np.array([self.k1]))
        if bad is not None:
            raise ValueError(bad)

    @property
    def pixels(self) -> int:
        return self.width * self.height

    @property
    def focal_px(self) -> float:
        """Focal length in pixels."""
        return focal_px(self.width, self.fov_deg)

    @property
    def vfov_deg(self) -> float:
        return float(np.degrees(2 * np.arctan((self.height / 2) / self.focal_px)))

    def pixel_offsets(self) -> tuple[np.ndarray, np.ndarray]:
        """(h*w,) pixel-centre offsets from the image centre in pixels, right and down, row-major."""
        u = np.arange(self.width) + 0.5 - self.width / 2
        v = np.arange(self.height) + 0.5 - self.height / 2
        uu, vv = np.meshgrid(u, v)
        return uu.ravel(), vv.ravel()

    def local_directions(self, fov_deg: float | None = None, k1: float | None = None) -> np.ndarray:
        """(h*w, 3) unit ray directions in the camera frame as (forward, left, up) components, row-major
        (``fov_deg`` / ``k1``: another field of view or distortion than the camera's)."""
        f = focal_px(self.width, self.fov_deg if fov_deg is None else fov_deg)
        uu, vv = self.pixel_offsets()
        x, y = uu / f, vv / f  # right, down
        g = undistort_factor(x * x + y * y, self.k1 if k1 is None else k1)
        d = np.stack([np.ones_like(x), -x * g, -y * g], axis=-1)
        return d / np.linalg.norm(d, axis=1, keepdims=True)

    def world_directions(self, yaw_deg: np.ndarray, pitch_deg: np.ndarray,
                         roll_deg: np.ndarray | None = None) -> np.ndarray:
        """(B, h, w, 3) unit world ray directions of B views."""
        rot = rotations(yaw_deg, pitch_deg, roll_deg)
        d = np.einsum("bij,pj->bpi", rot, self.local_directions())
        return d.reshape(len(rot), self.height, self.width, 3)


def index_camera(meta: Mapping[str, Any]) -> Camera:
    """The query camera of a localization index (``index.json``'s ``camera``: ``width``, ``height``, ``fov_deg``;
    :func:`citygeo.index_meta.read_index`), the one reader of it."""
    cam = meta["camera"]
    return Camera(int(cam["width"]), int(cam["height"]), float(cam.get("fov_deg", DEFAULT_FOV_DEG)))


def focal_px(width: int, fov_deg: float | np.ndarray) -> Any:
    """Focal length in pixels of a horizontal field of view."""
    return (width / 2) / np.tan(np.radians(fov_deg) / 2)


def undistort_factor(r2_distorted: np.ndarray, k1: float | np.ndarray) -> np.ndarray:
    """``g`` with ``g (1 + k1 g^2 r_d^2) = 1``: a distorted radius ``r_d`` times ``g`` is the pinhole radius
    (Newton's method from ``g = 1``; exactly 1 where ``k1 = 0``)."""
    a = np.asarray(k1, np.float64) * np.asarray(r2_distorted, np.float64)
    g = np.ones_like(a)
    for _ in range(UNDISTORT_STEPS):
        g = g - (g + a * g ** 3 - 1.0) / (1.0 + 3.0 * a * g * g)
    return g


def lens_problem(camera: Camera, fov_deg: np.ndarray, k1: np.ndarray) -> str | None:
    """Why views of this image size with these fields of view and ``k1`` cannot be rendered, or None: a
    barrel distortion whose fold radius the image corner passes (see the module doc)."""
    fov_deg, k1 = np.broadcast_arrays(np.asarray(fov_deg, np.float64), np.asarray(k1, np.float64))
    if not np.isfinite(k1).all():
        return "radial distortion k1 must be a finite number"
    neg = k1 < 0
    if not neg.any():
        return None
    corner = np.hypot(camera.width / 2, camera.height / 2) / focal_px(camera.width, fov_deg[neg])
    reach = (2.0 / 3.0) / np.sqrt(-3.0 * k1[neg])  # the largest distorted radius of the model
    over = corner > LENS_FOLD_MARGIN * reach
    if not over.any():
        return None
    i = int(np.flatnonzero(over)[0])
    return (f"radial distortion k1 = {k1[neg][i]:g} at a {fov_deg[neg][i]:g} deg field of view folds the image "
            f"corners back (corner radius {corner[i]:.3f}, the lens model reaches {reach[i]:.3f}); use a weaker "
            "k1 or a narrower field of view")


def rotations(yaw_deg: np.ndarray, pitch_deg: np.ndarray, roll_deg: np.ndarray | None = None) -> np.ndarray:
    """(B, 3, 3) camera-to-world rotations whose columns are forward, left and up (roll: see the module
    doc; None or 0 gives the grid's roll-free camera exactly)."""
    yaw = np.radians(np.atleast_1d(np.asarray(yaw_deg, np.float64)))
    pitch = np.radians(np.atleast_1d(np.asarray(pitch_deg, np.float64)))
    cy, sy, cp, sp = np.cos(yaw), np.sin(yaw), np.cos(pitch), np.sin(pitch)
    forward = np.stack([cy * cp, sy * cp, sp], axis=1)
    left = np.stack([-sy, cy, np.zeros_like(cy)], axis=1)
    up = np.cross(forward, left)
    if roll_deg is not None and np.any(np.asarray(roll_deg) != 0):
        roll = np.radians(np.broadcast_to(np.asarray(roll_deg, np.float64), yaw.shape))[:, None]
        cr, sr = np.cos(roll), np.sin(roll)
        left, up = left * cr + up * sr, up * cr - left * sr
    return np.stack([forward, left, up], axis=2)


@dataclass(frozen=True)
class CameraPoses:
    """Views to trace: local origins (n, 3), camera-to-world rotations (n, 3, 3; roll included) and,
    optionally, per-view horizontal fields of view and ``k1`` (n,) (None: the tracer camera's)."""

    origins: np.ndarray
    rotations: np.ndarray
    fov_deg: np.ndarray | None = None
    k1: np.ndarray | None = None

    def __post_init__(self) -> None:
        o = np.asarray(self.origins, np.float64).reshape(-1, 3)
        r = np.asarray(self.rotations, np.float64).reshape(-1, 3, 3)
        if len(o) != len(r):
            raise ValueError(f"{len(o)} origins for {len(r)} rotations")
        object.__setattr__(self, "origins", o)
        object.__setattr__(self, "rotations", r)
        for name in ("fov_deg", "k1"):
            v = getattr(self, name)
            if v is not None:
                v = np.broadcast_to(np.asarray(v, np.float64), (len(o),)).copy()
                if not np.isfinite(v).all():
                    raise ValueError(f"{name}: every view needs a finite value")
                object.__setattr__(self, name, v)
        if self.fov_deg is not None and not ((self.fov_deg > 0) & (self.fov_deg < 180)).all():
            raise ValueError("fov_deg: every field of view must be between 0 and 180 degrees")

    def __len__(self) -> int:
        return len(self.origins)

    @property
    def per_view_intrinsics(self) -> bool:
        """Whether the views carry their own field of view or distortion."""
        return self.fov_deg is not None or self.k1 is not None

    def take(self, index: Any) -> CameraPoses:
        """The views at ``index`` (a slice or an index array)."""
        return CameraPoses(self.origins[index], self.rotations[index],
                           None if self.fov_deg is None else self.fov_deg[index],
                           None if self.k1 is None else self.k1[index])

    def intrinsics(self, camera: Camera) -> tuple[np.ndarray, np.ndarray]:
        """Per view (fov_deg, k1), the camera's where the views carry none."""
        n = len(self)
        fov = self.fov_deg if self.fov_deg is not None else np.full(n, float(camera.fov_deg))
        k1 = self.k1 if self.k1 is not None else np.full(n, float(camera.k1))
        return fov, k1

    def check_lens(self, camera: Camera) -> None:
        """A ValueError where a view's distortion folds its image (see :func:`lens_problem`)."""
        if self.per_view_intrinsics:
            bad = lens_problem(camera, *self.intrinsics(camera))
            if bad is not None:
                raise ValueError(bad)

    @staticmethod
    def concat(parts: Sequence[CameraPoses], camera: Camera) -> CameraPoses:
        """One batch of several; per-view intrinsics are kept where any part has them."""
        if len(parts) == 1:
            return parts[0]
        per_view = any(p.per_view_intrinsics for p in parts)
        o = np.concatenate([p.origins for p in parts])
        r = np.concatenate([p.rotations for p in parts])
        if not per_view:
            return CameraPoses(o, r)
        fov, k1 = zip(*(p.intrinsics(camera) for p in parts), strict=True)
        return CameraPoses(o, r, np.concatenate(fov), np.concatenate(k1))

    @classmethod
    def from_array(cls, poses: np.ndarray, origin: Sequence[float] = (0.0, 0.0),
                   ground: float | np.ndarray = 0.0) -> CameraPoses:
        """Views of a pose array (n, 5 to 8) in :data:`POSE_ARRAY_COLUMNS` order: x, y (model CRS), yaw,
        pitch, z (height above ``ground``, the local z of the ground under each camera), then optionally
        roll, fov and k1. ``origin``: the AOI origin in the model CRS."""
        p = np.asarray(poses, np.float64)
        if p.ndim == 1:
            p = p[None]
        if p.ndim != 2 or not 5 <= p.shape[1] <= len(POSE_ARRAY_COLUMNS):
            raise ValueError(f"pose array of shape {p.shape}: expected (n, 5 to 8) columns "
                             f"{', '.join(POSE_ARRAY_COLUMNS)}")
        return cls.from_table({c: p[:, i] for i, c in enumerate(POSE_ARRAY_COLUMNS[:p.shape[1]])}, origin, ground)

    @classmethod
    def from_table(cls, table: Mapping[str, Any] | Any, origin: Sequence[float] = (0.0, 0.0),
                   ground: float | np.ndarray = 0.0) -> CameraPoses:
        """Views of named pose columns (a DataFrame or a mapping of arrays): ``x, y, z, yaw_deg, pitch_deg``
        and optionally ``roll_deg``, ``fov_deg``, ``k1`` (see :meth:`from_array`)."""
        def col(name: str) -> np.ndarray | None:
            if name not in table:
                return None
            return np.asarray(table[name], np.float64).reshape(-1)

        x, y, z = col("x"), col("y"), col("z")
        if x is None or y is None or z is None or col("yaw_deg") is None or col("pitch_deg") is None:
            raise ValueError("poses need x, y, z, yaw_deg and pitch_deg")
        o = np.stack([x - origin[0], y - origin[1], z + np.asarray(ground, np.float64)], axis=1)
        return cls(o, rotations(col("yaw_deg"), col("pitch_deg"), col("roll_deg")), col("fov_deg"), col("k1"))


def parse_image_size_px(text: str) -> tuple[int, int]:
    """``WxH`` in pixels, e.g. ``160x120``."""
    try:
        w, h = (int(p) for p in text.lower().split("x"))
        Camera(w, h)
    except ValueError:
        raise CityGeoError(f"bad image size {text!r}: use WxH in pixels, e.g. 160x120") from None
    return check_pixels(w, h, f"image size {text!r}")
