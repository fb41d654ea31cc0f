"""The evaluation measures on hand-computed cases (grid: origin (100, 200), step 10 m, 5x5 positions,
yaw every 5 degrees, pitch 0-15 every 3 degrees)."""

from __future__ import annotations

import numpy as np
import pytest

from citygeo.angles import angle_diff_deg
from learn.metrics import (
    Grid,
    NearestGridPose,
    cube_distance,
    evaluate_poses,
    per_view,
    pose_errors,
)

X0, Y0 = 100.0, 200.0
AOI = {"origin": [X0, Y0], "size": [40.0, 40.0], "grid": {"step": 10.0, "yaw_step": 5.0,
                                                           "pitch": [0.0, 3.0, 6.0, 9.0, 12.0, 15.0]}}
KEYS = ("n", "1nn", "3nn", "D<1_2d", "D<3_2d", "D<1_4d", "D<3_4d", "xy_err_mean_m", "xy_err_median_m",
        "yaw_err_mean_deg", "yaw_err_median_deg", "pitch_err_mean_deg", "pitch_err_median_deg")


@pytest.fixture(scope="module")
def grid():
    return Grid.from_aoi(AOI)


@pytest.fixture(scope="module")
def ref(grid):
    """Every training-grid pose, id = row."""
    ix, iy, iw, ip = np.meshgrid(np.arange(5), np.arange(5), np.arange(72), np.arange(6), indexing="ij")
    ix, iy, iw, ip = (a.ravel() for a in (ix, iy, iw, ip))
    poses = {"x": X0 + 10.0 * ix, "y": Y0 + 10.0 * iy, "yaw_deg": 5.0 * iw, "pitch_deg": 3.0 * ip}
    return poses, NearestGridPose(grid, grid.units(*poses.values()), np.arange(len(ix)))


def pose_id(ix, iy, iw, ip):
    return ((ix * 5 + iy) * 72 + iw) * 6 + ip


def P(x, y, yaw, pitch):
    return {"x": np.atleast_1d(np.asarray(x, float)), "y": np.atleast_1d(np.asarray(y, float)),
            "yaw_deg": np.atleast_1d(np.asarray(yaw, float)), "pitch_deg": np.atleast_1d(np.asarray(pitch, float))}


def nn(grid, matcher, true_id, pred):
    o = per_view(grid, pred, pred, matcher, np.atleast_1d(true_id))
    return bool(o["nn1"][0]), bool(o["nn3"][0])


def test_grid_from_aoi(grid):
    assert (grid.nx, grid.ny, grid.n_yaw, grid.n_pitch) == (5, 5, 72, 6)
    u = grid.units(*P(X0 + 25, Y0 + 10, 357.5, 7.5).values())
    assert np.allclose(u, [[2.5, 1.0, 71.5, 2.5]])


def test_exact_grid_hits(grid, ref):
    poses, matcher = ref
    ids = np.array([0, 1234, 5000, len(poses["x"]) - 1])
    sel = {k: v[ids] for k, v in poses.items()}
    o = per_view(grid, sel, sel, matcher, ids)
    assert o["nn1"].all() and o["nn3"].all()
    assert (o["d2"] == 0).all() and (o["d4"] == 0).all()


def test_near_misses(grid, ref):
    _, matcher = ref
    true = pose_id(2, 2, 18, 2)  # x 120, y 220, yaw 90, pitch 6
    assert nn(grid, matcher, true, P(X0 + 24, Y0 + 20, 90, 6)) == (True, True)  # 0.4 steps off
    assert nn(grid, matcher, true, P(X0 + 26, Y0 + 20, 90, 6)) == (False, True)  # 0.6: 2nd nearest
    assert nn(grid, matcher, true, P(X0 + 36, Y0 + 20, 90, 6)) == (False, False)  # 1.6: not among 3
    assert nn(grid, matcher, true, P(X0 + 20, Y0 + 20, 92.0, 7.0)) == (True, True)  # 0.4 yaw, 0.33 pitch
    assert nn(grid, matcher, true, P(X0 + 20, Y0 + 20, 93.0, 6)) == (False, True)  # 0.6 yaw steps


def test_yaw_wraps_around(grid, ref):
    _, matcher = ref
    at355 = pose_id(1, 1, 71, 0)
    at0 = pose_id(1, 1, 0, 0)
    assert nn(grid, matcher, at355, P(X0 + 10, Y0 + 10, 357.0, 0)) == (True, True)  # 0.4 past 355
    assert nn(grid, matcher, at355, P(X0 + 10, Y0 + 10, 358.0, 0)) == (False, True)  # nearer 0 (360) than 355
    assert nn(grid, matcher, at355, P(X0 + 10, Y0 + 10, 1.0, 0)) == (False, False)  # 1.2 steps from 355
    assert nn(grid, matcher, at0, P(X0 + 10, Y0 + 10, 358.0, 0)) == (True, True)  # 0.4 below 360 = 0
    assert nn(grid, matcher, at0, P(X0 + 10, Y0 + 10, -2.0, 0)) == (True, True)  # negative yaw wraps
    assert nn(grid, matcher, at0, P(X0 + 10, Y0 + 10, 722.0, 0)) == (True, True)  # two turns plus 2
    d, _ = matcher.query(grid.units(*P(X0 + 10, Y0 + 10, 357.5, 0).values()), k=2)
    assert np.allclose(d, [[0.5, 0.5]])  # 355 and 0 (= 360) are both half a step away


def test_far_predictions_do_not_wrap_in_x(grid, ref):
    _, matcher = ref
    d, ids = matcher.query(grid.units(*P(X0 - 1e6, Y0 + 10, 0, 0).values()), k=1)
    assert ids[0, 0] == pose_id(0, 1, 0, 0)  # the west edge, not the east one via a periodic box


def test_hyper_cube_boundaries_and_clipping(grid):
    true = P(X0 + 25, Y0 + 15, 2.5, 1.5)  # a mid-point: cube (2, 1, 0, 0)
    assert np.array_equal(grid.cubes(grid.units(*true.values())), [[2, 1, 0, 0]])

    def d(pred):
        o = per_view(grid, true, pred)
        return int(o["d2"][0]), int(o["d4"][0])

    assert d(P(X0 + 29.99, Y0 + 15, 2.5, 1.5)) == (0, 0)
    assert d(P(X0 + 30.0, Y0 + 15, 2.5, 1.5)) == (1, 1)  # on the grid line: the next cube
    assert d(P(X0 + 20.0, Y0 + 10, 0.0, 0.0)) == (0, 0)  # the cube's lower corner is inside it
    assert d(P(X0 + 1000, Y0 + 15, 2.5, 1.5)) == (1, 1)  # beyond the grid: the last cube (3)
    assert d(P(X0 - 50, Y0 + 15, 2.5, 1.5)) == (2, 2)  # before the grid: the first cube (0)
    assert d(P(X0 + 25, Y0 + 15, 2.5, 15.0)) == (0, 4)  # pitch 15 is the last line: cube 4
    assert d(P(X0 + 25, Y0 + 15, 2.5, -3.0)) == (0, 0)  # below the lowest pitch: cube 0


def test_yaw_cyclic_cube_distance(grid):
    true = P(X0 + 5, Y0 + 5, 357.5, 1.5)  # yaw cube 71
    for yaw, dist in ((0.5, 1), (4.9, 1), (5.0, 2), (349.9, 2), (350.0, 1), (352.4, 1), (180.0, 35)):
        o = per_view(grid, true, P(X0 + 5, Y0 + 5, yaw, 1.5))
        assert (int(o["d2"][0]), int(o["d4"][0])) == (0, dist), yaw
    assert cube_distance(np.array([[0, 0, 0, 0]]), np.array([[0, 0, 71, 0]]), 72)[1][0] == 1


def test_manhattan_two_versus_three(grid):
    true = P(X0 + 25, Y0 + 15, 2.5, 1.5)  # cube (2, 1, 0, 0)
    preds = P([X0 + 35, X0 + 35, X0 + 35, X0 + 35], [Y0 + 25, Y0 + 25, Y0 + 35, Y0 + 25],
              [2.5, 7.5, 2.5, 357.5], [1.5, 1.5, 1.5, 4.5])
    trues = {k: np.repeat(v, 4) for k, v in true.items()}
    o = per_view(grid, trues, preds)
    assert o["d2"].tolist() == [2, 2, 3, 2]
    assert o["d4"].tolist() == [2, 3, 3, 4]
    m = evaluate_poses(grid, trues, preds)
    assert m["D<1_2d"] == 0 and m["D<3_2d"] == 0.75 and m["D<3_4d"] == 0.25
    assert m["1nn"] is None and m["3nn"] is None


def test_shuffled_label_1nn(grid):
    """Task B: a hit is the shuffled label's pose, not the image's own pose."""
    own = P([X0, X0 + 10, X0 + 20, X0 + 30], [Y0] * 4, [0, 90, 180, 270], [0, 3, 6, 9])
    ids = np.arange(4)
    perm = np.array([2, 0, 3, 1])
    labels = {k: v[perm] for k, v in own.items()}
    m_label = evaluate_poses(grid, labels, labels, ref=own, true_ids=perm, ref_ids=ids)
    m_own = evaluate_poses(grid, labels, own, ref=own, true_ids=perm, ref_ids=ids)
    assert m_label["1nn"] == 1.0
    assert m_own["1nn"] == 0.0
    half = {k: np.where(np.arange(4) < 2, labels[k], own[k]) for k in own}
    assert evaluate_poses(grid, labels, half, ref=own, true_ids=perm, ref_ids=ids)["1nn"] == 0.5


def test_uneven_pitch_units():
    g = Grid.from_aoi({**AOI, "grid": {**AOI["grid"], "pitch": [0.0, 5.0, 15.0]}})
    assert np.allclose(g.pitch_units(np.array([0, 2.5, 10, 15, 20, -5])), [0, 0.5, 1.5, 2, 2.5, -1])


def test_l2_errors():
    e = pose_errors(P([0, 3], [0, 4], [350, 10], [0, 3]), P([3, 3], [4, 4], [10, 350], [3, 15]))
    assert np.allclose(e["xy_m"], [5, 0])
    assert np.allclose(e["yaw_deg"], [20, 20])
    assert np.allclose(e["pitch_deg"], [3, 12])
    assert angle_diff_deg(np.array([0.0]), np.array([180.0]))[0] == 180


def test_summary_keys_and_values(grid, ref):
    poses, _ = ref
    ids = np.array([10, 20, 30, 40])
    true = {k: v[ids] for k, v in poses.items()}
    pred = dict(true)
    pred["x"] = true["x"] + np.array([0, 0, 6, 16])
    m = evaluate_poses(grid, true, pred, ref=poses, true_ids=ids)
    assert set(KEYS) <= set(m)
    assert m["n"] == 4 and m["1nn"] == 0.5 and m["3nn"] == 0.75
    assert m["xy_err_mean_m"] == pytest.approx(5.5) and m["xy_err_median_m"] == pytest.approx(3.0)
