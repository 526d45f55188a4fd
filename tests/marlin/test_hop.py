"""Hops (``hop_mm``): between contacts over a fitted surface map the probe lifts and travels
just above the highest surface estimate along the move, not at the travel height. On the
simulated lab (realistic bench), through the real transports, judged by the simulator's truth:
no tip drags or presses anything while the head moves, and the time saved is real."""

from __future__ import annotations

import re
from pathlib import Path
from typing import Any

import pytest
from marlin_peers import contact_pose, run_sim

from labflow import clock as clocks
from labflow_fourpoint.effector import FourPointProbe
from labflow_marlin.driver import Marlin

labs = pytest.importorskip("labflow_sim.lab")
keithley = pytest.importorskip("labflow_keithley.driver")

TRAVEL_Z = 3.0  # the driver's default travel height
_Z = re.compile(r"G1 .*Z(-?[\d.]+)")


def visit(hop: float | None, transcript: Path, direct: bool = False) -> dict[str, Any]:
    """A height map, then a touchdown (by current onset) on every third film in turn, lifting
    after each (``direct``: moving straight on to the next, which lifts as it goes); what the
    truth saw, the Z of every lift (from the driver's transcript) and the modelled seconds the
    contacts took."""

    async def main() -> dict[str, Any]:
        sim = labs.make_lab(truth_maps=False, seed=0, bench="realistic")
        await sim.open()
        motion = Marlin(port=sim.addresses["marlin"], r0_mm=sim.config.head.r0_mm,
                        surface_z_mm=1.0, overtravel_mm=0.02, hop_mm=hop,
                        transcript=str(transcript))
        meter = keithley.Keithley2400(sim.addresses["keithley"], mode="point")
        try:
            await motion.open()
            await motion.home()
            await meter.open()
            probe = FourPointProbe({"motion": motion, "meter": meter, "light": None},
                                   touch="onset", height_map_points=4)
            poses = [p for f in sim.slide.film_set().films[::3] if (p := contact_pose(f))]
            await probe.prepare_plan(poses)
            mapped = len(transcript.read_text().splitlines())
            clock, lifts, ok = clocks.get(), [], []
            t0 = clock.now()
            for pose in poses:
                await motion.move_to(pose)
                ok.append((await probe.touchdown()).ok)
                await meter.make_safe()
                if not direct:
                    await motion.lift()
                    lifts.append((motion._command["z"], motion.surface_at(pose.x, pose.y)))
            await motion.lift()
            lines = transcript.read_text().splitlines()
            sent = [line for line in lines[:mapped] if " > " in line]
            return {"ok": ok, "lifts": lifts, "seconds": clock.now() - t0,
                    "blended": [line for line in lines[mapped:]
                                if " > " in line and _Z.search(line) and " X" in line],
                    "drags": sim.events("drag"), "damage": len(sim.slide.damage),
                    "overtravel": [e["max_overtravel_mm"] for e in sim.events("lift")],
                    "map_z": [float(z.group(1)) for line in sent if (z := _Z.search(line))]}
        finally:
            await meter.make_safe()
            await meter.close()
            await motion.close()
            await sim.close()

    return run_sim(main)


@pytest.fixture(scope="module")
def runs(tmp_path_factory) -> dict[str, dict[str, Any]]:
    tmp = tmp_path_factory.mktemp("hop")
    runs = {name: visit(hop, tmp / f"{name}.txt") for name, hop in (("hop", 0.3), ("no", None))}
    runs["on"] = visit(0.3, tmp / "on.txt", direct=True)
    return runs


def test_hops_stay_low_and_nothing_drags(runs):
    hop = runs["hop"]
    assert len(hop["ok"]) >= 10 and all(hop["ok"])
    for z, surface in hop["lifts"]:  # just clear of the surface there, far below the travel
        assert surface + 0.3 - 1e-3 <= z <= surface + 0.45 < TRAVEL_Z - 1.0
    assert hop["drags"] == [] and hop["damage"] == 0
    assert all(0.01 <= o <= 0.10 for o in hop["overtravel"]), hop["overtravel"]


def test_a_new_surface_is_mapped_from_the_travel_height(runs):
    """No hop over a surface not yet fitted: the touch-offs lift to the travel height."""
    lifts = [z for z in runs["hop"]["map_z"] if z > 2.0]
    assert lifts and all(z == pytest.approx(TRAVEL_Z) for z in lifts)


def test_without_hops_every_lift_goes_to_the_travel_height_and_takes_longer(runs):
    no, hop = runs["no"], runs["hop"]
    assert all(z == pytest.approx(TRAVEL_Z) for z, _ in no["lifts"])
    assert no["drags"] == [] and all(no["ok"])
    # A 2 mm lift and a 1.7 mm fast approach, against 0.3 mm each way: 0.3 s a contact.
    saved = (no["seconds"] - hop["seconds"]) / len(hop["ok"])
    assert saved > 0.3, saved


def test_moving_straight_on_rises_during_the_move_and_nothing_drags(runs):
    """Moved on from a contact without a lift first, Z rises alone only ``blend_mm`` above the
    surface and the rest of the way within the move's G1: quicker, and the truth saw no tip
    touch anything while the head moved."""
    on, hop = runs["on"], runs["hop"]
    assert len(on["ok"]) == len(hop["ok"]) and all(on["ok"])
    assert len(on["blended"]) >= len(on["ok"]) // 2, on["blended"]
    assert on["drags"] == [] and on["damage"] == 0
    assert all(0.01 <= o <= 0.10 for o in on["overtravel"]), on["overtravel"]
    saved = (hop["seconds"] - on["seconds"]) / len(on["ok"])
    assert saved > 0.02, saved
