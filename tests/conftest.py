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
