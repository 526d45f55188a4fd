"""Height tracking on the simulated lab: the touch-off map and the drift tracking of the
fourpoint probe's current-onset touchdowns, through the real transports (the Marlin driver on
the simulator's pty, the Keithley driver over pyvisa-py) and judged by the simulator's truth:
how far the tips really pressed at every touchdown."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest
from marlin_peers import contact_pose, run_sim

from labflow import clock as clocks
from labflow.geometry import Pose
from labflow_fourpoint.effector import FourPointProbe
from labflow_marlin.driver import Marlin

labs = pytest.importorskip("labflow_sim.lab")
keithley = pytest.importorskip("labflow_keithley.driver")

BAND_MM = (0.01, 0.10)  # the overtravel every touchdown must keep (issue 20)


async def bench(lab: dict, marlin: dict, probe: dict) -> tuple[Any, Marlin, Any, FourPointProbe]:
    """An opened simulated lab, and its Marlin and Keithley under a fourpoint probe that finds
    the surface by current onset (the default recipes' settings, as ``marlin``/``probe``
    override them)."""
    sim = labs.make_lab(truth_maps=False, **lab)
    await sim.open()
    motion = Marlin(port=sim.addresses["marlin"], r0_mm=sim.config.head.r0_mm,
                    **{"surface_z_mm": 1.0, "overtravel_mm": 0.02, **marlin})
    meter = keithley.Keithley2400(sim.addresses["keithley"], mode="point")
    await motion.open()
    await motion.home()
    await meter.open()
    effector = FourPointProbe({"motion": motion, "meter": meter, "light": None},
                              **{"touch": "onset", "height_map_points": 4, **probe})
    return sim, motion, meter, effector


async def close(sim: Any, motion: Marlin, meter: Any) -> None:
    await meter.make_safe()
    await meter.close()
    await motion.close()
    await sim.close()


def poses_on(sim: Any, every: int = 1) -> list[Pose]:
    films = sim.slide.film_set().films[::every]
    return [p for f in films if (p := contact_pose(f)) is not None]


def pressed(sim: Any) -> list[float]:
    """The truth: how far the tips pressed past the surface at each touchdown so far."""
    return [e["max_overtravel_mm"] for e in sim.events("lift")]


def in_band(overtravel: list[float]) -> bool:
    return all(BAND_MM[0] <= o <= BAND_MM[1] for o in overtravel)


def drift_day(track: bool, hours: float) -> tuple[list[bool], list[float], int]:
    """A slide under the probe for ``hours`` while the tips drift 40 µm/h down (the bench's
    worst): a height map, then a touchdown on each of 3 films every half simulated hour.
    Returns whether each touchdown made contact, every touchdown's true overtravel, and how
    many times the film was damaged."""

    async def main() -> tuple[list[bool], list[float], int]:
        sim, motion, meter, probe = await bench(
            {"seed": 5, "bench": {"preset": "ideal", "z_drift_um_per_h": -40.0}},
            {"track_heights": track}, {})
        try:
            poses = poses_on(sim, every=12)
            await probe.prepare_plan(poses)
            clock, made = clocks.get(), []
            while clock.now() < hours * 3600:
                for pose in poses:
                    await motion.move_to(pose)
                    made.append((await probe.touchdown()).ok)
                    await meter.make_safe()
                    await motion.lift()
                await clock.sleep(1800.0)
            return made, pressed(sim), len(sim.slide.damage)
        finally:
            await close(sim, motion, meter)

    return run_sim(main)


def test_tracking_keeps_the_overtravel_in_band_through_a_day_of_drift():
    made, overtravel, damage = drift_day(track=True, hours=24)
    assert len(made) >= 3 * 47 and all(made)
    assert len(overtravel) == len(made) + 3  # the touch-offs (one per film), then one each
    assert in_band(overtravel), (min(overtravel), max(overtravel))
    assert damage == 0


def test_without_tracking_the_same_drift_leaves_the_band():
    """The control: the map alone goes stale as the tips drift (0.3 mm, the clearance, in
    7.5 h), so the probe is driven into the film before current is first read. Fails if the
    tracking does nothing."""
    made, overtravel, damage = drift_day(track=False, hours=24)
    assert not in_band(overtravel) and max(overtravel) > 0.2  # past the driver's own limit
    assert not all(made) or damage > 0


def test_the_height_map_follows_a_bowed_slide():
    """Six touch-offs over a bowed, tilted slide, fitted as a quadratic: the map then gives the
    height under the tips at every other film to a few hundredths of a millimetre, so every
    touchdown after it finds the surface in its first, narrow search, in band."""

    async def main() -> None:
        sim, motion, meter, probe = await bench(
            {"seed": 16, "bench": "ideal"}, {},
            {"height_map_points": 6, "height_map_fit": "quadratic"})
        try:
            assert sim.slide.surface.bow > 0.1  # the premise: a bowed slide, 0.26 mm p2p
            poses = poses_on(sim)

            def truth(pose: Pose) -> float:  # where the lowest tip touches
                tips = sim.head.tip_positions(motion.command_for(pose))
                return float(sim.gantry.surface_at(tips).min())

            heights = np.array([truth(p) for p in poses])
            assert np.ptp(heights) > 0.15  # no one height would do
            await probe.prepare_plan(poses)
            assert motion.surface is not None and motion.surface.kind == "quadratic"
            assert motion.surface.points == 6
            misses = heights - [motion.surface_at(p.x, p.y) for p in poses]
            assert np.max(np.abs(misses)) < 0.03, misses
            for pose in poses:
                await motion.move_to(pose)
                contact = await probe.touchdown()
                assert contact.ok and contact.attempts == 1, contact.reason
                await meter.make_safe()
                await motion.lift()
            overtravel = pressed(sim)
            assert len(overtravel) == 6 + len(poses)
            assert in_band(overtravel), (min(overtravel), max(overtravel))
        finally:
            await close(sim, motion, meter)

    run_sim(main)
