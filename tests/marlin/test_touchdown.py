"""Touchdown and surface maps against a probe on springs over a surface of known height."""

from __future__ import annotations

import asyncio

import numpy as np
import pytest

from labflow_marlin.driver import MarlinParams
from labflow_marlin.surface import SurfaceMap, load_points
from labflow_marlin.touchdown import (
    MAX_OVERTRAVEL_MM,
    CurrentOnset,
    TouchPolicy,
    touch_down_map,
    touch_down_sensed,
)


class SpringProbe:
    """Z moves over a surface at ``surface_mm``; records how far it ever pressed past it."""

    def __init__(self, surface_mm: float, start_z: float = 5.0) -> None:
        self.surface, self.z = surface_mm, start_z
        self.deepest_press = 0.0
        self.moves: list[tuple[float, float]] = []

    async def move_z(self, z: float, speed_mm_s: float | None = None) -> None:
        self.moves.append((z, speed_mm_s))
        self.z = z
        self.deepest_press = max(self.deepest_press, self.surface - z)

    async def touching(self) -> bool:
        return self.z <= self.surface


@pytest.mark.parametrize("error_mm", [-0.19, -0.05, 0.0, 0.013, 0.1, 0.25])
def test_sensed_touchdown_stops_at_the_onset(error_mm):
    """The estimate is off by ``error_mm``; current onset still finds the surface."""
    policy = TouchPolicy(onset_step_mm=0.02, overtravel_mm=0.05, clearance_mm=0.3)
    probe = SpringProbe(surface_mm=1.0 + error_mm)
    contact = asyncio.run(touch_down_sensed(probe, 1.0, policy, probe))
    assert contact.ok and contact.sensed
    assert 0 < probe.deepest_press <= 0.02 + 0.05 + 1e-9 <= MAX_OVERTRAVEL_MM
    assert abs(contact.surface_mm - probe.surface) <= 0.02 + 1e-9
    assert probe.z == contact.z_mm
    assert min(z for z, _ in probe.moves) >= 1.0 - MAX_OVERTRAVEL_MM - 1e-9


def test_sensed_touchdown_never_goes_below_the_floor_and_says_why():
    policy = TouchPolicy(retries=2, onset_step_mm=0.02)
    probe = SpringProbe(surface_mm=0.7)  # far below the 1.0 mm estimate: never reached
    contact = asyncio.run(touch_down_sensed(probe, 1.0, policy, probe))
    assert not contact.ok and contact.attempts == 3
    assert "no current above the noise floor after 3 descents" in contact.reason
    assert probe.z == pytest.approx(1.3)  # lifted to the clearance height
    slow = [z for z, v in probe.moves if v == policy.slow_mm_s]
    assert min(slow) == pytest.approx(1.0 - MAX_OVERTRAVEL_MM)
    # The retry steps between the first descent's heights, 0.01 mm apart.
    assert slow[0] == pytest.approx(1.28)
    restart = next(i for i in range(1, len(slow)) if slow[i] > slow[i - 1])
    assert slow[restart] == pytest.approx(1.27)
    assert probe.deepest_press == 0.0


def test_sensed_touchdown_refuses_current_above_the_surface():
    probe = SpringProbe(surface_mm=1.0)
    probe.touching = lambda: asyncio.sleep(0, True)  # a short: current everywhere
    contact = asyncio.run(touch_down_sensed(probe, 1.0, TouchPolicy(retries=0), probe))
    assert not contact.ok and "current flows" in contact.reason


def test_map_touchdown_retries_slightly_deeper_within_the_limit():
    policy = TouchPolicy(overtravel_mm=0.05, retries=4, retry_step_mm=0.05)
    probe = SpringProbe(surface_mm=0.92)  # the map says 1.0: 0.08 mm too high
    contact = asyncio.run(touch_down_map(probe, 1.0, policy, probe.touching))
    assert contact.ok and contact.attempts == 2  # 0.05 mm short, then 0.10 mm: 0.02 pressed
    assert probe.deepest_press == pytest.approx(0.02)
    fast = [z for z, v in probe.moves if v == policy.fast_mm_s]
    assert fast == [pytest.approx(1.3)] * 2  # fast only down to the clearance height

    deep = SpringProbe(surface_mm=0.5)
    failed = asyncio.run(touch_down_map(deep, 1.0, policy, deep.touching))
    assert not failed.ok and failed.attempts == 4  # 0.05, 0.10, 0.15, 0.20: capped
    assert min(z for z, _ in deep.moves) == pytest.approx(1.0 - MAX_OVERTRAVEL_MM)
    assert "no contact after 4 attempts" in failed.reason and deep.z == pytest.approx(1.3)


def test_settings_that_could_overtravel_are_refused():
    with pytest.raises(ValueError, match="onset step"):
        TouchPolicy(onset_step_mm=0.18, overtravel_mm=0.05)
    with pytest.raises(ValueError):
        MarlinParams(port="x", overtravel_mm=0.3)
    with pytest.raises(ValueError, match="onset step"):
        MarlinParams(port="x", onset_step_mm=0.1, overtravel_mm=0.15)


class Meter:
    """A source meter over a probe: noise when lifted, G*V once every tip touches."""

    def __init__(self, probe: SpringProbe, conductance_s: float, noise_a: float) -> None:
        self.probe, self.g, self.noise = probe, conductance_s, noise_a
        self.rng = np.random.default_rng(4)

    async def sweep(self, voltages):
        g = self.g if self.probe.z <= self.probe.surface else 0.0
        return np.array([g * v + self.noise * self.rng.standard_normal() for v in voltages])


def test_current_onset_calibrates_its_floor_while_lifted():
    probe = SpringProbe(surface_mm=1.07)
    onset = CurrentOnset(Meter(probe, conductance_s=2e-10, noise_a=5e-12), bias_v=1.0)
    assert not onset.calibrated
    contact = asyncio.run(touch_down_sensed(probe, 1.0, TouchPolicy(), onset))
    assert onset.calibrated and 5e-12 < onset.floor_a < 2e-10  # noise < floor < contact
    assert contact.ok and 0 < probe.deepest_press <= 0.07 + 1e-9


def test_plane_and_bilinear_fits():
    truth = lambda x, y: 1.0 + 0.002 * x - 0.001 * y + 1e-5 * x * y  # noqa: E731
    corners = [(x, y, truth(x, y)) for x, y in [(10, 10), (90, 10), (10, 60), (90, 60)]]
    bilinear = SurfaceMap.fit(corners, "bilinear")
    assert bilinear.z_at(47.0, 33.0) == pytest.approx(truth(47.0, 33.0), abs=1e-9)
    plane = SurfaceMap.fit(corners, "plane")
    assert plane.rms_mm > 1e-3  # the twist is what a plane cannot follow
    tilted = [(x, y, 1.0 + 0.003 * x) for x, y, _ in corners[:3]]
    assert SurfaceMap.fit(tilted).z_at(50, 40) == pytest.approx(1.15)
    with pytest.raises(ValueError, match="at least 4"):
        SurfaceMap.fit(corners[:3], "bilinear")
    bowed = lambda x, y: 1.0 + 0.001 * x - 2e-5 * (x - 50) ** 2 - 3e-5 * (y - 35) ** 2  # noqa: E731
    grid = [(x, y, bowed(x, y)) for x in (10, 50, 90) for y in (10, 35, 60)]
    quadratic = SurfaceMap.fit(grid, "quadratic")
    assert quadratic.z_at(30.0, 35.0) == pytest.approx(bowed(30.0, 35.0), abs=1e-9)
    assert SurfaceMap.fit(grid, "bilinear").rms_mm > 1e-3  # a bow is not a warp
    with pytest.raises(ValueError, match="at least 6"):
        SurfaceMap.fit(grid[:5], "quadratic")
    with pytest.raises(ValueError, match="in a line"):
        SurfaceMap.fit([(0, 0, 1), (1, 1, 1), (2, 2, 1)])


def test_touch_off_points_from_a_jog_recording(tmp_path):
    path = tmp_path / "points.yaml"
    path.write_text(
        "points:\n"
        "- {label: touch-1, x: 10, y: 10, z: 1.05, yaw: 0}\n"
        "- {label: mark-3, x: 50, y: 50, z: 5, yaw: 0}\n"
        "- {label: touch-2, x: 90, y: 10, z: 1.10, yaw: 0}\n"
        "- {label: Touch C, x: 10, y: 60, z: 1.00, yaw: 0}\n"
    )
    points = load_points(path)
    assert points == [[10, 10, 1.05], [90, 10, 1.10], [10, 60, 1.00]]
    params = MarlinParams(port="x", surface_points=str(path))
    assert params.surface_points == str(path)


def test_a_narrowed_search_ends_where_nothing_conducts():
    """A tracked estimate is searched about closely; nothing there is a tip off the film, not
    a reason to press deeper (down to the limit, as a full-depth search would)."""
    policy = TouchPolicy(overtravel_mm=0.02, onset_step_mm=0.02, retries=2)
    probe = SpringProbe(surface_mm=0.9)  # 0.1 mm below the 1.0 estimate: outside the window
    contact = asyncio.run(touch_down_sensed(probe, 1.0, policy, probe, 0.03, 0.03))
    assert not contact.ok and contact.attempts == 1 and "within 0.03 mm" in contact.reason
    assert min(z for z, _ in probe.moves) == pytest.approx(0.97)
    near = SpringProbe(surface_mm=1.012)
    found = asyncio.run(touch_down_sensed(near, 1.0, policy, near, 0.03, 0.03))
    assert found.ok and 0 < near.deepest_press <= 0.04 + 1e-9
    high = SpringProbe(surface_mm=1.1)  # above the window: current at its top, start higher
    contact = asyncio.run(touch_down_sensed(high, 1.0, policy, high, 0.03, 0.03))
    assert contact.ok and contact.attempts == 2
    assert high.deepest_press == pytest.approx(1.1 - 1.03)  # the approach to the window's top
    assert 1.1 - contact.z_mm <= 0.04 + 1e-9  # and then one step and the press, as ever


def test_the_tracker_follows_drift_and_what_the_map_misses():
    from labflow_marlin.tracking import HeightTracker

    tracker = HeightTracker(lambda x, y: 1.0, length_mm=6.0, memory_s=900.0)
    assert tracker.z_at(10, 10) == 1.0 and tracker.window(10, 10, 0.02, 0.3) == 0.3
    rng = np.random.default_rng(0)
    spots = [*rng.uniform(0, 100, (194, 2)), *(50 + rng.uniform(-3, 3, (6, 2)))]
    for k, (x, y) in enumerate(spots):  # every 30 s: 40 um/h up; a 0.03 mm bump at (50, 50)
        bump = 0.03 * np.exp(-((x - 50) ** 2 + (y - 50) ** 2) / 50)
        tracker.add(x, y, 1.0 + 40e-3 * k * 30 / 3600 + bump, t=30.0 * k)
    drift = 40e-3 * 199 * 30 / 3600
    lag = 40e-3 * 900 / 3600  # an exponential memory of 900 s trails a ramp by 900 s of it
    assert tracker.z_at(10, 90) == pytest.approx(1.0 + drift - lag, abs=0.004)
    assert tracker.z_at(50, 50) - tracker.z_at(10, 90) > 0.02  # the bump, learned near it
    narrow = tracker.window(50, 50, 0.02, 0.3)
    assert 0.02 <= narrow < 0.05
    tracker.missed(narrow)  # nothing found: the next searches widen
    assert tracker.window(50, 50, 0.02, 0.3) > narrow
    assert tracker.level() == pytest.approx(1.0 + drift - lag, abs=0.01)
