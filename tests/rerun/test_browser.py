"""The web viewer in a real browser: Debian's chromium, driven by Playwright, draws a live run.

The recording holds a magenta slide image under a film whose map is mostly the colour map's
brightest yellow, with a corner of NaN (no data) that must let the slide show through. The
viewer's own interface uses neither colour: finding both in the screenshot shows our data was
drawn, in order, and not just the viewer's panels. The slide's trend line (blue, in the trend
view on the right) must rise left to right, as G_ph rises with composition. When the run ends
the page must not change: no "Data source failed" toast, the recording still shown.
"""

from __future__ import annotations

import re
import time
from pathlib import Path

import numpy as np
import pytest

from labflow.geometry import PixelFrame, PolygonRegion, Pose
from labflow.protocols import Event, Film, Image, Measurement, Target
from labflow_rerun import viewer as viewers
from labflow_rerun.sink import RerunSink

CHROMIUM = Path("/usr/bin/chromium")
ARGS = [
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
]
YELLOW = np.array([253, 231, 37])  # the top of the map's colour scale
MAGENTA = np.array([255, 0, 255])
BLUE = np.array([80, 140, 255])  # the trend line (and the slide's path, in the left column)
TREND = [(0.1, 1e-8), (0.5, 1e-7), (0.9, 1e-6)]  # composition, median G_ph (S)
AFTER_S = 8.0  # how long the page is watched after the run ends (the toast came within 2 s)
DEADLINE_S = 45.0  # loading the viewer's wasm on a busy 2-core machine takes most of this

pytestmark = pytest.mark.skipif(
    not CHROMIUM.exists(),
    reason="needs Debian's chromium at /usr/bin/chromium (.ci/run installs it)",
)


def log_a_small_run(sink: RerunSink) -> None:
    square = PolygonRegion(np.array([[0, 0], [8, 0], [8, 8], [0, 8]], float))
    film = Film("A1", square, (4, 4), {"composition": 0.5})
    slide = np.zeros((48, 48, 3), np.uint8)
    slide[..., [0, 2]] = 255  # magenta, in BGR as cameras give it
    image = Image(slide, PixelFrame((-1.875, -1.875), 0.25))
    sink.handle(Event("films", {"batch": "0", "films": [film], "image": image}))
    poses = [Pose(2 + 2 * i, 4, 15 * i) for i in range(3)]
    targets = [Target("A1", i, p) for i, p in enumerate(poses)]
    sink.handle(Event("plan", {"batch": "0", "targets": targets, "contact_mm": 1.5}))
    v = np.linspace(-40, 40, 40)
    for i, pose in enumerate(poses):
        arrays = {"voltage": v, "i_dark": 1e-9 * v, "i_light": (2 + i) * 1e-9 * v}
        m = Measurement("A1", i, pose, "measured", True, fields={"g_ph_S": 1e-7}, arrays=arrays)
        sink.handle(Event("measurement", {"batch": "0", "measurement": m}, t_sim=float(i)))
    values = np.full((32, 32), 2e-7, np.float32)  # 2x the median: the scale's top, yellow
    values[:8] = 0.5e-7
    values[20:, 20:] = np.nan  # outside the film: transparent
    grid = {"values": values, "origin_mm": (0.125, 0.125), "mm_per_px": 0.25}
    data = {"batch": "0", "film": "A1", "median": 1e-7, "metadata": film.metadata, "map": grid}
    sink.handle(Event("film_analysis", data, t_sim=3.0))
    points = [[comp, g, f"B{i}"] for i, (comp, g) in enumerate(TREND)]
    for comp, g, name in points:
        data = {"batch": "0", "film": name, "median": g, "metadata": {"composition": comp}}
        sink.handle(Event("film_analysis", data, t_sim=4.0))
    trend = {"points": points, "spearman": 1.0}
    sink.handle(Event("slide_analysis", {"batch": "0", "trend": trend}, t_sim=5.0))
    sink.rec.flush()


def test_the_web_viewer_draws_a_live_recording_in_chromium(
    probe_run, tmp_path, capsys, monkeypatch
):
    from playwright.sync_api import sync_playwright

    # as on a terminal: the viewer serves on after the run (until Ctrl-C, at exit)
    monkeypatch.setattr(viewers, "on_terminal", lambda: True)
    t0, ended = time.monotonic(), False
    sink = RerunSink(
        probe_run, viewer="web", web_port=0, x_array="voltage", trend_key="composition"
    )
    try:
        url = re.search(r"web viewer at (\S+)", capsys.readouterr().err).group(1)
        log_a_small_run(sink)
        with sync_playwright() as p:
            browser = p.chromium.launch(executable_path=str(CHROMIUM), args=ARGS)
            try:
                page = browser.new_page(viewport={"width": 960, "height": 600})
                # nothing leaves the machine: the viewer's fonts, version check and telemetry
                page.route(re.compile(r"^(?!http://127\.0\.0\.1[:/]).*"), lambda r: r.abort())
                page.goto(url)
                canvas = page.locator("canvas").first
                canvas.wait_for(state="visible", timeout=DEADLINE_S * 1000)
                loaded_s = time.monotonic() - t0
                shot = tmp_path / "viewer.png"
                while True:  # poll: the recording arrives and is drawn a moment after load
                    page.screenshot(path=shot, clip=canvas.bounding_box())
                    pixels = _read_png(shot)
                    yellow, magenta = (_near(pixels, c) for c in (YELLOW, MAGENTA))
                    line = _trend_line(pixels)
                    drawn = yellow.sum() > 500 and magenta.sum() > 500 and len(line[0]) > 50
                    if drawn or time.monotonic() - t0 > DEADLINE_S:
                        break
                    time.sleep(1.0)
                drawn_s = time.monotonic() - t0
                sink.close()  # the run ends
                ended = True
                changed = []
                end = time.monotonic() + AFTER_S
                while time.monotonic() < end:
                    time.sleep(1.0)
                    page.screenshot(path=tmp_path / "after.png", clip=canvas.bounding_box())
                    changed.append(_changed(pixels, _read_png(tmp_path / "after.png")))
            finally:
                browser.close()
    finally:
        if not ended:
            sink.close()
        sink.viewer.stop()  # kept after the run (the program's exit would wait for Ctrl-C)
    print(f"screenshot: {shot}; viewer loaded {loaded_s:.1f} s, drawn {drawn_s:.1f} s")
    assert pixels.shape[0] >= 300 and pixels.shape[1] >= 500
    assert pixels[..., :3].astype(float).std() > 10  # not a blank canvas
    assert yellow.sum() > 500, "the film's map never appeared in the viewer"
    assert magenta.sum() > 500, "the slide image never showed (through the map's NaN corner)"
    # the NaN corner is magenta, not black: with a map drawn opaque it would be black
    rows, cols = np.nonzero(yellow)
    corner = pixels[rows.max() - 5, cols.max() - 5]
    assert _near(corner[None, None], MAGENTA).all(), f"the map's NaN corner shows {corner}"
    # the trend rises left to right: screen rows run down, so row falls as column grows
    rows, cols = _trend_line(pixels)
    assert len(rows) > 50, "the trend line never appeared"
    assert np.polyfit(cols, rows, 1)[0] < -0.5, "the trend line does not rise left to right"
    # after the run the page stays as it was: a toast would change about 5% of it
    assert max(changed) < 0.01, f"the page changed when the run ended: {changed}"


def _trend_line(pixels: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Rows and columns of the trend line's blue in the right-hand column (the trend view)."""
    right = pixels[:, pixels.shape[1] * 3 // 4 :]
    rows, cols = np.nonzero(_near(right, BLUE))
    return rows, cols


def _changed(before: np.ndarray, after: np.ndarray) -> float:
    """The fraction of pixels that differ visibly between two screenshots."""
    if before.shape != after.shape:
        return 1.0
    return float((~_near(after, before.astype(int))).mean())


def _near(pixels: np.ndarray, colour: np.ndarray) -> np.ndarray:
    return np.abs(pixels[..., :3].astype(int) - colour).max(axis=-1) < 30


def _read_png(path: Path) -> np.ndarray:
    import cv2

    bgr = cv2.imread(str(path), cv2.IMREAD_COLOR)
    return bgr[..., ::-1]
