"""Shared, session-wide simulator objects: generating and rendering cost about a second each."""

from __future__ import annotations

import numpy as np
import pytest

from labflow_sim.render import SimCamera
from labflow_sim.slide import Slide


@pytest.fixture(scope="session")
def slide() -> Slide:
    return Slide.generate(seed=0)


@pytest.fixture(scope="session")
def slides(slide: Slide) -> list[Slide]:
    """Four slides, for statistics over seeds."""
    return [slide] + [Slide.generate(seed=s) for s in (1, 2, 3)]


@pytest.fixture(scope="session")
def camera(slide: Slide) -> SimCamera:
    return SimCamera(slide)


@pytest.fixture(scope="session")
def labels(camera: SimCamera) -> np.ndarray:
    return camera.label_image()


@pytest.fixture(scope="session")
def clean_frame(camera: SimCamera) -> np.ndarray:
    return camera.frame(noise=False)
