"""Shared fixtures: paths of the real city data shipped with the project (tests/data, citygeo/samples)."""

from __future__ import annotations

from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT / "tests" / "data"
SAMPLES = ROOT / "citygeo" / "samples"


@pytest.fixture(scope="session")
def data_dir() -> Path:
    return DATA


@pytest.fixture(scope="session")
def berlin_sample() -> Path:
    """The embedded Berlin LoD2 tile (Kreuzberg), CityGML 2.0, gzip."""
    return SAMPLES / "berlin_lod2_3910_5817.gml.gz"
