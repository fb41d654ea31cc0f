"""The photo descriptor: silhouette inputs, the camera warp and segmenter damage of its training
(:mod:`learn.descriptor`, :mod:`learn.descriptor_train`), and the candidates' rank fusion (:mod:`learn.fusion`)."""

from __future__ import annotations

import numpy as np
import pytest

from learn.descriptor import DescriptorSpec, PlaceNet, describe, silhouette_edges, silhouette_input
from learn.descriptor_train import TrainSpec, TrainViews, photo_views, train_descriptor, warp_camera
from learn.fusion import PositionLookup, Ranking, fuse, positions_from_views, recall_at


def building(h: int = 30, w: int = 40) -> np.ndarray:
    b = np.zeros((h, w), np.uint8)
    b[10:, 5:18] = 1
    b[16:, 22:35] = 1
    return b


def test_warp_is_the_identity_at_the_render_camera():
    b = building()
    out, known = warp_camera(b, 60.0, 60.0, 0.0, 0.0, 0.0)
    assert known.all() and np.array_equal(out, b > 0)


def test_a_wider_camera_leaves_an_unknown_border_and_keeps_the_centre():
    b = building()
    out, known = warp_camera(b, 60.0, 90.0, 0.0, 0.0, 0.0)
    assert not known[:, 0].any() and not known[0].any() and known[15, 20]
    assert out[15, 20] == (b[15, 20] > 0)
    narrow, k2 = warp_camera(b, 60.0, 40.0, 0.0, 0.0, 0.0)
    assert k2.all()  # a crop: every ray stays in the view


def test_a_rolled_camera_tilts_the_roof_line():
    b = np.zeros((30, 40), np.uint8)
    b[15:] = 1  # a flat roof line across the view
    out, known = warp_camera(b, 60.0, 60.0, 8.0, 0.0, 0.0)
    tops = [int(np.argmax(out[:, c])) for c in (8, 32) if known[:, c].any()]
    assert len(tops) == 2 and tops[0] != tops[1]


def test_silhouette_input_channels():
    b = building(60, 80)
    unknown = np.zeros_like(b)
    unknown[:, 40:50] = 1  # a tree
    x = silhouette_input(b[None], unknown[None], (30, 40))
    assert x.shape == (1, 3, 30, 40) and x.dtype == np.float32
    assert x[0, 2, :, 20:25].max() == 0 and x[0, 2, :, :19].min() == 1  # known
    assert x[0, 1, :, 20:25].max() == 0  # no building where unknown
    e = silhouette_edges(b[None])[0]
    assert e[9, 10] and not e[20, 10]  # the roof line, not the facade's inside


def test_photo_views_are_damaged_inputs_of_three_channels(tmp_path):
    n = 32
    rng = np.random.default_rng(0)
    cells = np.array([[i % 8, i // 8, 0, 0] for i in range(n)])
    faces = np.stack([np.roll(building(), int(rng.integers(0, 40)), axis=1) for _ in range(n)])
    views = TrainViews(np.zeros_like(faces), faces, cells[:, 0] * 5.0, cells[:, 1] * 5.0, np.zeros(n), np.zeros(n),
                       cells)
    spec = TrainSpec(photo=True, clean_share=0.0)
    x = photo_views(views, np.arange(n), spec, rng)
    assert x.shape == (n, 3, 30, 40)
    assert (x[:, 2] < 1).any(axis=(1, 2)).mean() > 0.5  # most views have unknown pixels
    model, rec = train_descriptor(views, tmp_path, DescriptorSpec(hw=(30, 40), dim=16, inputs="silhouette"),
                                  TrainSpec(steps=2, batch=16, groups=4, warmup=1, photo=True))
    assert rec["steps"] == 2 and describe(model, x).shape == (n, 16)


def test_an_old_spec_reads_as_lean():
    d = DescriptorSpec(hw=(15, 20)).as_dict()
    d.pop("inputs")
    assert DescriptorSpec.from_dict(d).inputs == "lean"
    assert PlaceNet(DescriptorSpec(hw=(15, 20), inputs="silhouette")).body[0][0].in_channels == 3


def test_rank_fusion_keeps_every_retrieved_place():
    a = Ranking(np.array([3, 1, 2]), np.array([10.0, 20.0, 30.0]))
    b = Ranking(np.array([2, 4]), np.array([31.0, 40.0]))
    f = fuse([a, b])
    assert f.positions[0] == 2  # ranked by both
    assert set(f.positions.tolist()) == {1, 2, 3, 4}
    assert f.yaw_deg[list(f.positions).index(2)] == 31.0  # the yaw of its best rank
    xy = np.array([[0.0, 0], [10, 0], [20, 0], [30, 0], [40, 0]])
    r = recall_at([a, b], xy, np.array([[19.0, 0], [41.0, 0]]), ks=(1, 5))
    assert r == {"recall@1": 0.0, "recall@5": 1.0}


def test_views_become_positions_by_first_occurrence():
    lookup = PositionLookup(np.array([[0.0, 0], [5, 0]]))
    view_pos = lookup(np.array([[5.0, 0], [0, 0], [5, 0], [7, 7]]))
    assert view_pos.tolist() == [1, 0, 1, -1]
    r = positions_from_views(np.array([2, 3, 1, 0, -1]), view_pos, np.array([0.0, 90, 180, 270]))
    assert r.positions.tolist() == [1, 0] and r.yaw_deg.tolist() == [180.0, 90.0]


@pytest.mark.parametrize("bad", ["rgb", ""])
def test_unknown_inputs_are_refused(bad):
    from citygeo.errors import CityGeoError

    with pytest.raises(CityGeoError):
        DescriptorSpec(inputs=bad)
