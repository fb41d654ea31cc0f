"""Pose labels: quaternion round trips over every grid orientation, the hemisphere jump, the circle target."""

from __future__ import annotations

import numpy as np
import pytest

from citygeo.angles import angle_diff_deg
from citygeo.errors import CityGeoError
from learn.labels import (
    ORIENTATIONS,
    LabelCodec,
    decode_orientation,
    encode_orientation,
    quaternion_to_yaw_pitch,
    yaw_pitch_to_quaternion,
)


def grid_orientations(mid: bool = False):
    yaw = np.arange(72) * 5.0 + (2.5 if mid else 0.0)
    pitch = np.arange(6) * 3.0 if not mid else np.arange(5) * 3.0 + 1.5
    y, p = np.meshgrid(yaw, pitch)
    return y.ravel(), p.ravel()


@pytest.mark.parametrize("mid", [False, True])
@pytest.mark.parametrize("orientation", ORIENTATIONS)
def test_round_trip_every_grid_orientation(orientation, mid):
    yaw, pitch = grid_orientations(mid)
    y2, p2 = decode_orientation(encode_orientation(yaw, pitch, orientation), orientation)
    assert angle_diff_deg(y2, yaw).max() < 1e-9
    assert np.abs(p2 - pitch).max() < 1e-9
    assert np.all((y2 >= 0) & (y2 < 360))


def test_quaternion_is_unit_on_one_hemisphere():
    yaw, pitch = grid_orientations()
    q = yaw_pitch_to_quaternion(yaw, pitch)
    assert np.allclose(np.linalg.norm(q, axis=1), 1)
    assert q[:, 0].min() >= 0
    # the sign does not matter for decoding, nor does the scale
    y2, p2 = quaternion_to_yaw_pitch(-3.0 * q)
    assert angle_diff_deg(y2, yaw).max() < 1e-9 and np.abs(p2 - pitch).max() < 1e-9


def test_quaternion_convention_forward_axis():
    """R = Rz(yaw) Ry(-pitch): yaw counter-clockwise from east, pitch up positive (citygeo.grid)."""
    w, x, y, z = yaw_pitch_to_quaternion([90.0], [15.0])[0]
    forward = np.array([1 - 2 * (y * y + z * z), 2 * (x * y + w * z), 2 * (x * z - w * y)])
    assert np.allclose(forward, [0.0, np.cos(np.deg2rad(15)), np.sin(np.deg2rad(15))])
    assert np.allclose(yaw_pitch_to_quaternion([0.0], [0.0]), [[1, 0, 0, 0]])


def test_hemisphere_quaternion_jumps_at_180_and_circle_does_not():
    q = yaw_pitch_to_quaternion([175.0, 180.0, 185.0], [0.0, 0.0, 0.0])
    assert np.linalg.norm(q[2] - q[0]) > 1.9  # 10 degrees apart, labels nearly antipodal
    c = encode_orientation(np.array([175.0, 185.0, 355.0, 5.0]), np.zeros(4), "circle")
    assert np.linalg.norm(c[1] - c[0]) < 0.2 and np.linalg.norm(c[3] - c[2]) < 0.2
    # the quaternion is continuous across 355 -> 0 (both on w > 0)
    q = yaw_pitch_to_quaternion([355.0, 0.0], [0.0, 0.0])
    assert np.linalg.norm(q[1] - q[0]) < 0.1


def test_codec_positions_normalized_by_aoi():
    codec = LabelCodec((1000.0, 2000.0), (400.0, 200.0))
    lab = codec.encode(np.array([1000.0, 1400.0, 1200.0]), np.array([2000.0, 2200.0, 2050.0]),
                       np.array([0.0, 90.0, 270.0]), np.array([0.0, 3.0, 15.0]))
    assert lab.shape == (3, 6) and lab.dtype == np.float32
    assert np.allclose(lab[:, :2], [[0, 0], [1, 1], [0.5, 0.25]])
    back = codec.decode(lab)
    assert np.allclose(back["x"], [1000, 1400, 1200], atol=1e-3)
    assert np.allclose(back["y"], [2000, 2200, 2050], atol=1e-3)
    assert np.allclose(back["yaw_deg"], [0, 90, 270], atol=1e-4)
    assert np.allclose(back["pitch_deg"], [0, 3, 15], atol=1e-4)


def test_bad_orientation_name():
    with pytest.raises(CityGeoError, match="orientation"):
        LabelCodec((0, 0), (1, 1), "euler")
