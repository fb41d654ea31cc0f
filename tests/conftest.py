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


@pytest.fixture(autouse=True)
def _torch_threads_restored() -> Iterator[None]:
    """torch's thread count as it was before the test (where torch is loaded; a test never loads it for this)."""
    torch = sys.modules.get("torch")
    before = torch.get_num_threads() if torch is not None else None
    yield
    torch = sys.modules.get("torch")
    if torch is not None and before is not None and torch.get_num_threads() != before:
        torch.set_num_threads(before)
