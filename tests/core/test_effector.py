"""The contact-effector base: roles, contact rules from params, one contact's steps, and
estimates that come from the devices."""

from __future__ import annotations

import asyncio
import math
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from labflow import recipe
from labflow.geometry import PolygonRegion, Pose
from labflow.kinematics import MotionModel
from labflow.plugins import get_registry
from labflow.protocols import Contact, Film
from labflow_fourpoint.effector import FourPointParams, FourPointProbe
from labflow_profilometer.effector import Profilometer

ROOT = Path(__file__).resolve().parents[2]
FILM = Film("F1", PolygonRegion(np.array([[0, 0], [10, 0], [10, 8], [0, 8]], float)), (5, 4))


def test_the_old_probe_mm_still_sets_the_contact_length():
    assert FourPointParams(probe_mm=3.0).rules().contact_length == 3.0
    assert FourPointParams(contact_mm=3.5).rules().contact_length == 3.5
    assert FourPointParams().rules().contact_length == 4.5
    with pytest.raises(ValueError, match="contact_mm"):
        FourPointParams(contact_mm=-1)


def test_a_missing_role_is_refused_when_the_effector_is_made():
    with pytest.raises(ValueError, match="fourpoint needs devices for roles: light"):
        FourPointProbe({"motion": object(), "meter": object()})


def _estimate(text: str) -> float | None:
    """The per-contact estimate, from what a stage graph gives it: the recipe, the registry."""
    loaded = recipe.check(recipe.parse(text, "r.yaml"))
    return FourPointProbe.estimate_contact_s(SimpleNamespace(recipe=loaded.recipe,
                                                             registry=get_registry()))


def test_the_dry_run_estimate_is_the_devices_own():
    text = (ROOT / "recipes" / "probe-smoke.yaml").read_text()
    model = MotionModel()  # the Marlin's defaults
    reading = 2 * 1.0 / 50 + 0.25 + 0.002  # the Keithley's at its defaults (50 Hz, autozero)
    check = 8 * (2 * 0.1 / 50 + 0.007)  # the contact check's burst of 8 at 0.1 NPLC
    drift = (1.0 + 1.0 + 5 * reading) / 25  # the reference's re-measure, once in 25 contacts
    expected = (2 * 40 * reading + 1.0 + 0.3 + model.move_time(Pose(0, 0, 0), Pose(5, 0, 20))
                + 2 * model.z_time(3.0 - 1.0) + check + drift)
    assert _estimate(text) == pytest.approx(expected, rel=1e-12)
    # The meter's own params change its part, and nothing else.
    slower = text.replace("mode: buffered}", "mode: buffered, nplc: 2}")
    assert _estimate(slower) == pytest.approx(
        expected + (2 * 40 + 5 / 25) * 2 * 1.0 / 50, rel=1e-12)
    # The Marlin's travel height changes the touchdown's part.
    higher = text.replace("surface_z_mm: 1.0}", "surface_z_mm: 1.0, travel_z_mm: 5.0}")
    assert _estimate(higher) == pytest.approx(
        expected - 2 * model.z_time(2.0) + 2 * model.z_time(4.0), rel=1e-12)


def test_a_device_that_cannot_tell_its_time_makes_the_estimate_unknown():
    class SilentMeter:  # a SourceMeter with no estimate_sweep_s
        async def sweep(self, voltages): ...
        async def make_safe(self) -> None: ...

    registry = get_registry()

    class Registry:
        def get(self, kind: str, name: str):
            return SilentMeter if name == "keithley2400" else registry.get(kind, name)

    loaded = recipe.load(ROOT / "recipes" / "probe-smoke.yaml")
    graph = SimpleNamespace(recipe=loaded.recipe, registry=Registry())
    assert FourPointProbe.estimate_contact_s(graph) is None


class _Head:
    def __init__(self, log: list[str]) -> None:
        self.log = log

    async def move_to(self, pose: Pose) -> None:
        self.log.append("move")

    async def touchdown(self) -> Contact:
        self.log.append("touchdown")
        return Contact(True, z_mm=1.0)

    async def lift(self) -> None:
        self.log.append("lift")


class _BrokenGauge:
    async def scan(self, length_mm: float, points: int):
        raise OSError("gauge unplugged")


def test_a_fault_in_contact_lifts_and_is_raised():
    log: list[str] = []
    probe = Profilometer({"motion": _Head(log), "gauge": _BrokenGauge()})
    with pytest.raises(OSError, match="unplugged"):
        asyncio.run(probe.measure(FILM, Pose(5, 4, 10), 0))
    assert log == ["move", "touchdown", "lift"]


def test_a_pose_that_fails_the_check_is_never_touched():
    log: list[str] = []
    probe = Profilometer({"motion": _Head(log), "gauge": _BrokenGauge()})
    m = asyncio.run(probe.measure(FILM, Pose(9.5, 4, 0), 0))
    assert (m.status, m.valid, log) == ("skipped", False, [])
    assert "leaves the film" in m.reason and math.isfinite(m.pose.x)
