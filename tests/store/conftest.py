"""Fixtures of the station tests (test_station.py, test_station_recovery.py)."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).parent))  # for station_helpers


@pytest.fixture
def url(postgresql) -> str:
    """A fresh database on the worker's throwaway PostgreSQL server."""
    return postgresql.new_database()


@pytest.fixture
def recipe(small_slide_recipe, tmp_path) -> Path:
    """The campaign recipe cut to small slides."""
    return small_slide_recipe("photoconductivity-campaign.yaml", tmp_path)
