"""The skyline channel (:mod:`learn.skyline`) on synthetic skylines drawn through the camera model."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from learn import skyline as sk
from render.camera import Camera
from render.label_sets import BUILDING, GROUND, SKY, UNKNOWN


def skyline_fn(seed: int):
    """A random skyline: elevation (deg) per world azimuth, piecewise constant like building tops, some open."""
    rng = np.random.default_rng(seed)
    edges = np.sort(rng.uniform(0, 360, 40))
    tops = np.where(rng.random(40) < 0.2, -5.0, rng.uniform(3, 20, 40))

    def f(az: np.ndarray) -> np.ndarray:
        i = np.searchsorted(edges, np.mod(az, 360.0)) % len(edges)
        return tops[i]

    return f


def draw(f, width: int, height: int, fov: float, yaw: float, pitch: float, roll: float = 0.0) -> np.ndarray:
    """Building mask (h, w): pixels whose ray is below the skyline (open columns show none)."""
    d = Camera(width, height, fov).world_directions(np.array([yaw]), np.array([pitch]), np.array([roll]))[0]
    az = np.degrees(np.arctan2(d[..., 1], d[..., 0]))
    el = np.degrees(np.arcsin(np.clip(d[..., 2], -1, 1)))
    return (el < f(az)) & (el > -1.0)  # the buildings stand on the horizon


def grid_index(fns, width=40, height=30, fov=60.0, pitches=(0.0, 10.0)):
    rows, faces = [], []
    for i, f in enumerate(fns):
        for yaw in range(0, 360, 30):
            for p in pitches:
                rows.append({"x": float(i * 10), "y": 0.0, "yaw_deg": float(yaw), "pitch_deg": p})
                faces.append(draw(f, width, height, fov, yaw, p))
    pano, pos, top = sk.panoramas_from_views([np.array(faces, np.uint8)], pd.DataFrame(rows), width, height, fov)
    return sk.SkylineIndex(pano, pos[["x", "y"]].to_numpy(), top), pano, top


@pytest.fixture(scope="module")
def world():
    fns = [skyline_fn(s) for s in range(30)]
    return fns, *grid_index(fns)


def test_panorama_recovers_the_skyline(world):
    fns, _, pano, top = world
    assert pano.dtype == np.float16 and pano.shape == (30, sk.BINS) and not np.isnan(pano).any()
    az = np.arange(sk.BINS) + 0.5
    truth = np.clip(fns[3](az), sk.FLOOR_DEG, top)
    got = np.minimum(pano[3].astype(float), top)
    # a view's pixel is 1.5 deg; away from the steps the boundary is within a pixel
    assert np.median(np.abs(got - truth)) < 1.5
    assert np.mean(np.abs(got - truth) < 2.0) > 0.85
    assert 29 < top < 34  # pitch 10 plus half the vertical field of view, less the corners


@pytest.mark.parametrize("fov", [45.0, 60.0, 80.0])
def test_a_query_finds_its_place_and_yaw_at_any_fov(world, fov):
    fns, index, _, _ = world
    hits, yaw_err = 0, []
    for i in range(0, 30, 3):
        yaw = 37.0 + 11 * i
        mask = draw(fns[i], 80, 60, fov, yaw, 5.0)
        rb, ru = sk.column_tops(mask[None])
        qs = [sk.query_skyline(rb[0], ru[0], 60, h) for h in sk.hypotheses([45.0, 60.0, 80.0], [0.0, 5.0, 10.0])]
        m = index.match(qs, k=5)
        hits += int(m.order[0] == i)
        if m.order[0] == i:
            yaw_err.append(abs((m.yaw_deg[0] - yaw + 180) % 360 - 180))
    assert hits >= 8
    assert np.median(yaw_err) < 1.0


def test_a_wrong_fov_alone_matches_worse(world):
    fns, index, _, _ = world
    mask = draw(fns[7], 80, 60, 80.0, 200.0, 5.0)
    rb, ru = sk.column_tops(mask[None])
    right = index.match([sk.query_skyline(rb[0], ru[0], 60, sk.Hypothesis(80.0, 5.0))], candidates=[7])
    wrong = index.match([sk.query_skyline(rb[0], ru[0], 60, sk.Hypothesis(45.0, 5.0))], candidates=[7])
    assert right.cost[0] < wrong.cost[0]


def test_unknown_pixels_are_missing_not_open(world):
    fns, index, _, _ = world
    mask = draw(fns[12], 80, 60, 60.0, 90.0, 5.0)
    roles = np.where(mask, BUILDING, SKY).astype(np.uint8)
    roles[40:, :] = np.where(mask[40:, :], BUILDING, GROUND)
    roles[:, 10:30] = UNKNOWN  # a tree over a third of the view
    rb, ru = sk.view_tops(None, roles=roles[None])
    q = sk.query_skyline(rb[0], ru[0], 60, sk.Hypothesis(60.0, 5.0))
    m = index.match([q], k=3)
    assert m.order[0] == 12
    # the same tree read as "no building" is what the mask must prevent
    rb2, _ = sk.column_tops((roles == BUILDING)[None])
    q2 = sk.query_skyline(rb2[0], np.full_like(rb2[0], 60), 60, sk.Hypothesis(60.0, 5.0))
    assert q.bins_known <= q2.bins_known - 10  # the tree's columns are left out


def test_a_car_below_the_horizon_hides_nothing():
    rb = np.array([[60, 60]])
    ru = np.array([[50, 20]])  # a car low in column 0, a pole up into the sky in column 1
    az, el = sk.edge_angles(2, 60, 60.0, 0.0)
    _, e, state = sk.column_skylines(rb, ru, az, el)
    assert state[0, 0] == sk.OPEN and e[0, 0] == sk.FLOOR_DEG
    assert state[0, 1] == sk.MISSING


def test_roll_hypothesis_reads_a_rolled_query(world):
    fns, index, _, _ = world
    mask = draw(fns[20], 80, 60, 60.0, 150.0, 5.0, roll=8.0)
    rb, ru = sk.column_tops(mask[None])
    q0 = sk.query_skyline(rb[0], ru[0], 60, sk.Hypothesis(60.0, 5.0, 0.0))
    q8 = sk.query_skyline(rb[0], ru[0], 60, sk.Hypothesis(60.0, 5.0, 8.0))
    c0 = index.match([q0], candidates=[20]).cost[0]
    c8 = index.match([q8], candidates=[20]).cost[0]
    assert c8 < c0


def test_save_and_load(tmp_path, world):
    _, index, pano, top = world
    pos = pd.DataFrame({"x": index.xy[:, 0], "y": index.xy[:, 1]})
    sk.save_skyline(tmp_path / "skyline", pano, pos, top, {})
    back, p = sk.load_skyline(tmp_path / "skyline")
    assert np.array_equal(back.panoramas, pano.astype(np.float32)) and back.top == top and len(p) == 30
