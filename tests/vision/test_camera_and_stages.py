"""The OpenCV camera against a recorded video, and capture -> rectify -> segment in the engine."""

from __future__ import annotations

import asyncio
from pathlib import Path

import cv2
import numpy as np
import pytest

from labflow import clock as clocks
from labflow import hookimpl
from labflow import recipe as recipes
from labflow.engine import Engine, compile_recipe
from labflow.errors import UsageError
from labflow.geometry import PixelFrame
from labflow.plugins import Registry, make_manager
from labflow.protocols import FilmSet
from labflow.store import open_existing
from labflow_vision.camera import OpenCVCamera
from labflow_vision.scoring import score


def _write_video(path: Path, frames: list[np.ndarray], fps: float = 10.0) -> Path:
    h, w = frames[0].shape[:2]
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), fps, (w, h))
    assert writer.isOpened()
    for f in frames:
        writer.write(f)
    writer.release()
    return path


@pytest.fixture(scope="module")
def video(tmp_path_factory, camera) -> Path:
    """Six noisy frames of the simulated slide, recorded as MJPG."""
    frames = [camera.frame(seed=s) for s in range(6)]
    return _write_video(tmp_path_factory.mktemp("video") / "bench.avi", frames)


def _decoded(path: Path) -> list[np.ndarray]:
    cap = cv2.VideoCapture(str(path))
    out = []
    while True:
        ok, f = cap.read()
        if not ok:
            return out
        out.append(f)


def test_a_capture_is_the_mean_of_consecutive_frames(video):
    decoded = _decoded(video)
    assert len(decoded) == 6
    cam = OpenCVCamera(source=str(video), frames=3, warmup=1)

    async def two() -> tuple[np.ndarray, np.ndarray]:
        await cam.open()
        try:
            return await cam.capture(), await cam.capture()
        finally:
            await cam.close()

    first, second = asyncio.run(two())
    for got, idx in ((first, [1, 2, 3]), (second, [4, 5, 0])):  # the recording loops
        want = np.rint(np.mean([decoded[i].astype(np.float32) for i in idx], axis=0))
        assert got.dtype == np.uint8 and got.shape == decoded[0].shape
        assert np.abs(got.astype(int) - want).max() <= 1
    # Averaging lowers the noise: frame-to-frame differences shrink.
    single = np.std(decoded[1].astype(float) - decoded[2].astype(float))
    assert np.std(first.astype(float) - second.astype(float)) < 0.75 * single
    assert cam.locked == {"exposure": False, "white_balance": False}  # a file has no knobs


def test_a_camera_that_cannot_open_is_one_line(tmp_path):
    cam = OpenCVCamera(source=str(tmp_path / "absent.avi"))
    with pytest.raises(UsageError, match="cannot open video"):
        asyncio.run(cam.open())


class _Collect:
    """The end of a test pipeline: keeps what reaches it."""

    got: list = []

    async def run(self, ctx, inbox, emit) -> None:
        async for item in inbox:
            _Collect.got.append(item)


class _TestPlugin:
    @hookimpl
    def labflow_register_stages(self):
        return {"collect": _Collect}


RECIPE = """
name: vision-stages
devices:
  cam: {{plugin: opencv-camera, params: {{source: "{video}", frames: 2, warmup: 0}}}}
layout:
  grid: {{rows: 5, cols: 7, pitch_mm: 10, origin_mm: [30, 25]}}
  metadata: {{composition: {{linspace: [0, 1]}}}}
pipeline:
  - {{stage: capture, devices: {{camera: cam}}}}
{middle}
  - {{stage: collect}}
"""


@pytest.mark.parametrize("middle", [
    "  - {stage: rectify, params: {calibration: simulated-bench, mm_per_px: 0.06}}\n"
    "  - {stage: segment}",
    "  - {stage: segment, params: {calibration: simulated-bench}}",
], ids=["rectified", "camera-frame"])
def test_capture_rectify_segment_in_the_engine(tmp_path, video, slide, camera, middle):
    path = tmp_path / "recipe.yaml"
    path.write_text(RECIPE.format(video=video, middle=middle))
    registry = Registry(make_manager(extra=[_TestPlugin()]))
    loaded = recipes.check(recipes.load(path), registry)
    engine = Engine(compile_recipe(loaded, registry), tmp_path / "run", clocks.make(False, 1.0))
    _Collect.got = []
    outcome = asyncio.run(engine.run())
    assert outcome.state.value == "finished", outcome.error
    (films,) = _Collect.got
    assert isinstance(films, FilmSet) and films.batch == "0"
    assert [f.id for f in films.films] == [f.id for f in slide.films]
    for film, true in zip(films.films, slide.films, strict=True):
        assert film.metadata["composition"] == pytest.approx(true.composition)
        assert np.hypot(*(np.array(film.centroid) - true.outline.vertices.mean(0))) < 0.2
        assert film.crop.shape == (200, 200) and film.crop_frame.mm_per_px == 0.117
    labels = films.image.metadata["labels"]
    if "rectify" in middle:
        assert isinstance(films.image.frame, PixelFrame)
        assert films.image.frame.mm_per_px == 0.06
    else:  # segmented in the camera frame: the labels are the truth's pixels
        assert films.image.frame is None
        assert np.median(score(camera.label_image(), labels).iou) > 0.97
    # The films were made durable with their layout metadata as soon as they were found.
    store = open_existing(tmp_path / "run")
    try:
        kept = store.films()
    finally:
        store.close()
    assert [f["id"] for f in kept] == [f.id for f in slide.films]
    assert kept[-1]["metadata"]["composition"] == pytest.approx(1.0)
