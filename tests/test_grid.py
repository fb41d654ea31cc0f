"""The pose grid, presets and argument parsing."""

from __future__ import annotations

import numpy as np
import pytest

from citygeo.errors import CityGeoError
from citygeo.grid import axis_positions, pose_grid
from citygeo.settings import GRID_PRESETS, GridSpec, parse_range


def test_paper_preset_matches_the_paper():
    g = GRID_PRESETS["paper"].grid
    assert g.yaws == [5.0 * i for i in range(72)]
    assert g.pitch == (0.0, 3.0, 6.0, 9.0, 12.0, 15.0)
    assert g.camera_height == 1.7
    assert GRID_PRESETS["paper"].image_size == (160, 120)


def test_grid_counts_and_midpoints():
    poses = pose_grid((100.0, 200.0), (40.0, 20.0), GridSpec(step=10.0))
    train = poses[poses.split == "train"]
    test = poses[poses.split == "test"]
    assert len(train) == 5 * 3 * 72 * 6
    assert len(test) == 4 * 2 * 72 * 5
    assert train.x.min() == 100.0 and train.x.max() == 140.0 and train.y.max() == 220.0
    # mid-points of cells, inside the grid
    assert sorted(test.x.unique()) == [105.0, 115.0, 125.0, 135.0]
    assert sorted(test.y.unique()) == [205.0, 215.0]
    assert sorted(test.pitch_deg.unique()) == [1.5, 4.5, 7.5, 10.5, 13.5]
    assert test.yaw_deg.min() == 2.5 and test.yaw_deg.max() == 357.5
    # a test row's indices are those of its cell's lower corner
    row = test[(test.x == 125.0) & (test.y == 215.0) & (test.yaw_deg == 357.5) & (test.pitch_deg == 13.5)].iloc[0]
    assert (row.ix, row.iy, row.iyaw, row.ipitch) == (2, 1, 71, 4)
    assert poses.pose.is_unique and (poses.z == 1.7).all()
    # the views of one position are contiguous (renderers and loaders rely on the order)
    first = train.groupby(["ix", "iy"]).pose.agg(["min", "max"])
    assert ((first["max"] - first["min"]) == 72 * 6 - 1).all()


def test_axis_positions_inclusive():
    assert axis_positions(60.0, 10.0).tolist() == [0, 10, 20, 30, 40, 50, 60]
    assert axis_positions(65.0, 10.0).tolist() == [0, 10, 20, 30, 40, 50, 60]


def test_parse_range():
    assert parse_range("0:15:3") == (0.0, 3.0, 6.0, 9.0, 12.0, 15.0)
    assert parse_range("0,6,12") == (0.0, 6.0, 12.0)
    with pytest.raises(CityGeoError):
        parse_range("0:15")
    with pytest.raises(CityGeoError):
        parse_range("a,b")


def test_bad_grid_specs():
    with pytest.raises(ValueError):
        GridSpec(yaw_step=7.0)
    with pytest.raises(ValueError):
        GridSpec(step=0.0)
    assert np.isclose(GridSpec(yaw_step=45).yaws[-1], 315.0)
