"""Shared set-up for the pose-predictor tests: one torch thread, small fixed films."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).parent))  # for sdcnn_helpers

torch = pytest.importorskip("torch")
torch.set_num_threads(1)

@pytest.fixture(scope="session")
def held_out_films():
    """A fixed, small held-out set: other seeds and outline mix than training."""
    from labflow_sdcnn.shapes import HELD_OUT_MIX, HELD_OUT_SEED, make_films

    return make_films(HELD_OUT_MIX, 40, HELD_OUT_SEED + 17)


@pytest.fixture(scope="session")
def shipped():
    """The default predictor with the shipped weights (loaded once)."""
    from labflow_sdcnn.predictors import SdcnnPredictor

    return SdcnnPredictor()
