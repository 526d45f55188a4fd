"""Session set-up shared by every test."""

from __future__ import annotations

import os
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
THIRD_PARTY = ROOT / "tests" / "fixtures" / "thirdparty"

# A third-party plugin made visible through a real entry point: its .dist-info sits on
# sys.path, exactly as if it were pip-installed. Subprocesses get it through PYTHONPATH.
sys.path.insert(0, str(THIRD_PARTY))
os.environ["PYTHONPATH"] = os.pathsep.join(
    [str(THIRD_PARTY), *filter(None, [os.environ.get("PYTHONPATH")])]
)


@pytest.fixture(autouse=True)
def _fresh_registry(monkeypatch: pytest.MonkeyPatch):
    """Each test starts with a registry built from the environment it sets."""
    from labflow import plugins

    plugins.reset_registry()
    yield
    plugins.reset_registry()
