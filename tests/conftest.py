"""Shared fixtures: paths of the real city data shipped with the project (tests/data, citygeo/samples)."""

from __future__ import annotations

from pathlib import Path

import pytest

from citygeo.settings import BERLIN_SAMPLE

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT / "tests" / "data"


@pytest.fixture(scope="session")
def data_dir() -> Path:
    return DATA


@pytest.fixture(scope="session")
def berlin_sample() -> Path:
    """The embedded Berlin LoD2 tile (Kreuzberg), CityGML 2.0, gzip."""
    return BERLIN_SAMPLE


# a 100 x 50 m strip of the sample in two 50 m tiles (x 391400-391500, y 5817800-5817850): the tiny index
TINY_INDEX_BBOX = "391400,5817800,391500,5817850"
TINY_INDEX_FLAGS = ["--bbox", TINY_INDEX_BBOX, "--tile", "50", "--margin", "60", "--preset", "demo", "--step", "10",
                    "--size", "40x30", "--steps", "12", "--calibration", "10", "-q"]


@pytest.fixture(scope="session")
def tiny_index(tmp_path_factory, berlin_sample) -> Path:
    """The tiny two-tile index of the Berlin sample (:data:`TINY_INDEX_FLAGS`), built once per session; tests
    that damage it work on a copy."""
    from pipeline.cli import main as cli

    out = tmp_path_factory.mktemp("tiny-index") / "idx"
    assert cli(["index", berlin_sample, "-o", out, *TINY_INDEX_FLAGS]) == 0
    return out
