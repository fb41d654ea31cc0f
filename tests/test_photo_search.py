"""The search over the camera unknowns: a view rendered with roll and another field of view is found with them,
from lean images and from a label map's silhouette; unknown pixels are left out of the score."""

from __future__ import annotations

import numpy as np
import pytest
from helpers.bundles import berlin_bundle

from citygeo.bundle import read_bundle

SIZE = (80, 60)


@pytest.fixture(scope="module")
def refiners(tmp_path_factory):
    from locate.search import Refiner, SearchConfig
    from render.camera import Camera

    b = read_bundle(berlin_bundle(tmp_path_factory))
    small = dict(coarse_xy=2.0, coarse_yaw=5.0, coarse_pitch=(0.0,), keep=2, cma_generations=10)
    cam = Camera(*SIZE, 60.0)
    return b, {mode: Refiner(b, cam, config=SearchConfig(roll=True, fov_range=(45.0, 80.0), score=mode, **small))
               for mode in ("lean", "silhouette")}


def _truth(b, k: int):
    from citygeo.queries import free_space_poses

    t = free_space_poses(b, 24, seed=11)[["x", "y", "yaw_deg", "pitch_deg", "z"]].to_numpy()
    return t[k]


@pytest.mark.parametrize("mode,k,roll,fov", [("lean", 1, 4.0, 68.0), ("silhouette", 1, -3.5, 55.0)])
def test_roll_and_fov_round_trip(refiners, mode, k, roll, fov):
    from render.camera import CameraPoses

    b, refs = refiners
    ref = refs[mode]
    t = _truth(b, k)
    views = CameraPoses.from_array(np.array([[*t, roll, fov]]), b.origin)
    e, f, sky = ref.scorer(1).render_sky(views)
    assert e[0].sum() > 40  # a view with something to see
    seed = t[:4] + np.array([1.0, -1.0, 3.0, 1.0])
    ans = ref.localize(e[0], f[0], seed[None], sky=sky[0] if mode == "silhouette" else None)
    assert ans.pose.shape == (7,) and -10 <= ans.pose[5] <= 10 and 45 <= ans.pose[6] <= 80
    assert abs(ans.pose[5] - roll) < 1.0, ans.pose
    assert abs(ans.pose[6] - fov) < 2.5, ans.pose
    assert np.hypot(*(ans.pose[:2] - t[:2])) < 1.5, ans.pose
    # without --roll the search keeps roll 0 and the fov it is told
    from dataclasses import replace

    plain = ref.with_config(replace(ref.config, roll=False, fov_range=None))
    a0 = plain.localize(e[0], f[0], seed[None], sky=sky[0] if mode == "silhouette" else None)
    assert a0.pose[5] == 0.0 and a0.pose[6] == pytest.approx(60.0) and a0.score < ans.score


def test_unknown_pixels_are_left_out(refiners):
    from render.camera import CameraPoses

    b, refs = refiners
    ref = refs["lean"]
    t = _truth(b, 1)
    views = CameraPoses.from_array(np.array([[*t, 0.0, 60.0]]), b.origin)
    e, f, _ = ref.scorer(1).render_sky(views)
    junk_e, junk_f = e[0].copy(), f[0].copy()
    junk_e[30:, 20:50] = 1  # a "tree" full of edges over the lower middle
    junk_f[30:, 20:50] = 0
    unknown = np.zeros_like(junk_e)
    unknown[30:, 20:50] = 1
    hyp = np.array([[*t, 0.0, 60.0]])
    q_masked = ref.prepare(1, junk_e, junk_f, unknown, None, "lean")
    q_plain = ref.prepare(1, junk_e, junk_f, None, None, "lean")
    assert ref.score(1, q_masked, hyp)[0] > ref.score(1, q_plain, hyp)[0] + 0.05
    assert ref.score(1, q_masked, hyp)[0] > 0.97
