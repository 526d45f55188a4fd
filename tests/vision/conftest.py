"""Shared simulator objects for the vision tests: slides and frames cost about a second each."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from labflow_sim.render import SimCamera
from labflow_sim.slide import Slide, SlideConfig


@pytest.fixture(scope="session", autouse=True)
def _two_threads():
    cv2.setNumThreads(2)  # the shared machine's cores


@pytest.fixture(scope="session")
def slide() -> Slide:
    return Slide.generate(SlideConfig(seed=0))


@pytest.fixture(scope="session")
def camera(slide: Slide) -> SimCamera:
    return SimCamera(slide)


@pytest.fixture(scope="session")
def frame(camera: SimCamera) -> np.ndarray:
    return camera.frame(seed=5)


@pytest.fixture(scope="session")
def truth(camera: SimCamera) -> np.ndarray:
    return camera.label_image()


@pytest.fixture(scope="session")
def sim_calibration():
    from labflow_vision.pipeline import SIM_BENCH, load_calibration

    return load_calibration(SIM_BENCH)


@pytest.fixture(scope="session")
def boards(camera: SimCamera):
    """Eight checkerboard photos through the simulated lens."""
    from labflow_sim.fixtures import checkerboard_views

    return checkerboard_views(camera.model, n_views=8, seed=11)


@pytest.fixture(scope="session")
def intrinsics(boards):
    from labflow_vision.calibration import calibrate_intrinsics

    return calibrate_intrinsics([(f"board {i}", v.image) for i, v in enumerate(boards)],
                                (9, 6), 5.0)
