"""Shared fixtures: paths of the real city data shipped with the project (tests/data, citygeo/samples), and
torch's thread count put back after every test (it is process-wide, and it changes float sums)."""

from __future__ import annotations

import sys
from collections.abc import Iterator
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


@pytest.fixture(autouse=True)
def _torch_threads_restored() -> Iterator[None]:
    """torch's thread count as it was before the test (where torch is loaded; a test never loads it for this)."""
    torch = sys.modules.get("torch")
    before = torch.get_num_threads() if torch is not None else None
    yield
    torch = sys.modules.get("torch")
    if torch is not None and before is not None and torch.get_num_threads() != before:
        torch.set_num_threads(before)
