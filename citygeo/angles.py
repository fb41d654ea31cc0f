"""Angles in degrees, the one owner of their arithmetic: the wrap-around, the difference of two angles, and the
heading beside the yaw.

``yaw_deg`` is a camera's direction counter-clockwise from east (the maths convention the renderer uses);
``heading_deg`` is the same direction clockwise from north (the GIS / compass convention):
``heading = (90 - yaw) mod 360``. Yaw 0 (east) is heading 90, yaw 90 (north) heading 0. Every function takes a
float or an array and returns a float array of the input's shape (a 0-d array for a float: ``float(...)`` it).
"""

from __future__ import annotations

from typing import Any

import numpy as np


def wrap_deg(angle_deg: Any) -> np.ndarray:
    """The angle in [-180, 180): ``((a + 180) mod 360) - 180`` (a longitude, or a signed angle between two yaws)."""
    return np.mod(np.asarray(angle_deg, np.float64) + 180.0, 360.0) - 180.0


def angle_diff_deg(a: Any, b: Any) -> np.ndarray:
    """The absolute difference of two angles the short way round, in [0, 180]."""
    return np.abs(wrap_deg(np.asarray(a, np.float64) - np.asarray(b, np.float64)))


def heading_from_yaw(yaw_deg: Any) -> np.ndarray:
    """The GIS heading (clockwise from north, in [0, 360)) of citygeo's yaw (counter-clockwise from east).

    Parameters
    ----------
    yaw_deg : float or array-like
        Yaw angles in degrees.

    Returns
    -------
    numpy.ndarray
        ``(90 - yaw_deg) % 360``, of the input's shape.
    """
    return np.mod(90.0 - np.asarray(yaw_deg, np.float64), 360.0)


def yaw_from_heading(heading_deg: Any) -> np.ndarray:
    """citygeo's yaw (counter-clockwise from east, in [0, 360)) of a GIS heading; the inverse of
    :func:`heading_from_yaw` (the same formula: the map is its own inverse)."""
    return np.mod(90.0 - np.asarray(heading_deg, np.float64), 360.0)


__all__ = ["angle_diff_deg", "heading_from_yaw", "wrap_deg", "yaw_from_heading"]
