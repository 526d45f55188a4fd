"""Fixtures for the Marlin driver tests; the peers themselves live in ``marlin_peers``."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).parent))

from marlin_peers import ScriptedPeer  # noqa: E402


@pytest.fixture
def port(tmp_path: Path) -> Path:
    return tmp_path / "ttyMarlin"


@pytest.fixture
def peer(port: Path):
    p = ScriptedPeer(port)
    yield p
    p.close()
