"""The driver against the simulated lab, judged by the simulator's truth: where the gantry
really is, where the contact really landed, what the tips really pressed, which faults hit."""

from __future__ import annotations

import asyncio
from collections.abc import Awaitable, Callable
from typing import Any

import numpy as np
import pytest
import yaml
from marlin_peers import contact_pose, run_sim

from labflow import clock
from labflow.geometry import Pose
from labflow_marlin.driver import Marlin, NotHomedError
from labflow_marlin.link import MarlinError, MarlinTimeout
from labflow_marlin.surface import SurfaceMap, load_points
from labflow_marlin.touchdown import MAX_OVERTRAVEL_MM, CurrentOnset

labs = pytest.importorskip("labflow_sim.lab")

Main = Callable[[Any, Marlin], Awaitable[None]]


def with_lab(main: Main, lab: dict | None = None, **params: Any) -> None:
    """Open a simulated lab and a driver on its Marlin port, run ``main``, close both."""

    async def run() -> None:
        sim = labs.make_lab(truth_maps=False, **{"seed": 5, **(lab or {})})
        await sim.open()
        marlin = Marlin(port=sim.addresses["marlin"], r0_mm=sim.config.head.r0_mm, **params)
        try:
            await marlin.open()
            await marlin.home()
            await main(sim, marlin)
        finally:
            await marlin.close()
            await sim.close()

    run_sim(run)


def gantry_at(sim: Any, command: Pose) -> bool:
    x, y, _, yaw = sim.gantry.position()
    return bool(np.allclose([x, y, yaw], [command.x, command.y, command.theta_deg], atol=1e-6))


def faults(sim: Any, kind: str) -> list[dict]:
    return [e for e in sim.events("fault") if e["fault"] == kind]


def test_corrupted_and_dropped_bytes_are_resent_and_moves_land(tmp_path):
    rng = np.random.default_rng(1)
    targets = [Pose(float(x), float(y), float(t)) for x, y, t in
               zip(rng.uniform(30, 120, 12), rng.uniform(20, 90, 12), rng.uniform(0, 44, 12),
                   strict=True)]

    async def main(sim: Any, marlin: Marlin) -> None:
        for pose in targets:
            await marlin.move_to(pose)
            assert gantry_at(sim, marlin.command_for(pose))
        assert len(faults(sim, "corrupt")) + len(faults(sim, "drop")) >= 4
        assert marlin._link.resends >= 3  # noqa: SLF001  (the link's own count)

    lab = {"faults": {"seed": 2, "rates": {"marlin": {"corrupt": 0.12, "drop": 0.06}}}}
    with_lab(main, lab, transcript=str(tmp_path / "wire.log"))
    wire = (tmp_path / "wire.log").read_text()
    assert "Resend:" in wire and "Error:" in wire


def test_a_marlin_that_stops_answering_times_out_when_the_model_says():
    # Lines: M110, M115, G28, M114 -> the 5th is the first move's G1, and the Marlin hangs.
    lab = {"faults": {"events": [{"device": "marlin", "kind": "hang", "on_command": 5}]}}

    async def main(sim: Any, marlin: Marlin) -> None:
        target = Pose(120.0, 90.0, 30.0)
        command = marlin.command_for(target)
        start = clock.get().now()
        with pytest.raises(MarlinTimeout, match="no answer to 'G1 X"):
            await marlin.move_to(target)
        modelled = marlin.motion_model.move_time(Pose(0.0, 0.0, 0.0), command)
        assert modelled > 1.0
        assert clock.get().now() - start == pytest.approx(marlin.timeout_for(modelled), abs=1e-6)
        assert not marlin.homed and faults(sim, "hang")

    with_lab(main, lab)


def test_a_disconnect_leads_to_a_reconnect_and_a_rehome_before_the_next_move(tmp_path):
    # Once while idle (at 6 s), once in the middle of a long move (at 20 s).
    events = [{"device": "marlin", "kind": "disconnect", "at_s": 6.0, "duration_s": 1.5},
              {"device": "marlin", "kind": "disconnect", "at_s": 20.0, "duration_s": 1.0}]
    wire = tmp_path / "wire.log"

    async def main(sim: Any, marlin: Marlin) -> None:
        await marlin.move_to(Pose(40.0, 30.0, 0.0))
        await asyncio.sleep(7.0 - clock.get().now())
        assert not marlin.homed  # it saw the port go
        await marlin.move_to(Pose(60.0, 50.0, 10.0))
        assert marlin.reconnects == 1 and marlin.homes == 2
        assert gantry_at(sim, marlin.command_for(Pose(60.0, 50.0, 10.0)))
        await asyncio.sleep(19.6 - clock.get().now())
        far = Pose(140.0, 110.0, 0.0)  # about 1.4 s away
        await marlin.move_to(far)  # cut off half way: reconnect, re-home, the same move again
        assert marlin.reconnects == 2 and marlin.homes == 3
        assert gantry_at(sim, marlin.command_for(far))
        assert len(faults(sim, "disconnect")) == 2

    with_lab(main, {"faults": {"events": events}}, transcript=str(wire))
    sent = [line.split(" > ", 1)[1] for line in wire.read_text().splitlines() if " > " in line]
    commands = [line.split(" ", 1)[1].rsplit("*", 1)[0] for line in sent]
    sessions = [i for i, c in enumerate(commands) if c.startswith("M110")]
    assert len(sessions) == 3
    for begin in sessions[1:]:  # after each reconnect: G28 comes before any G1
        after = commands[begin:]
        first_move = next(i for i, c in enumerate(after) if c.startswith("G1"))
        assert "G28" in after[:first_move]


def corner_contacts(films: list) -> list[Pose]:
    """A valid pose on the film nearest each corner of the array that can hold one."""
    rows = max(f.metadata["row"] for f in films)
    cols = max(f.metadata["col"] for f in films)
    poses = []
    for corner in [(0, 0), (0, cols), (rows, 0), (rows, cols)]:
        by_distance = sorted(films, key=lambda f: abs(f.metadata["row"] - corner[0])
                             + abs(f.metadata["col"] - corner[1]))
        poses.append(next(p for f in by_distance if (p := contact_pose(f)) is not None))
    return poses


def test_touchdown_finds_the_tilted_surface_at_every_corner(tmp_path):
    points = tmp_path / "points.yaml"
    meter_module = pytest.importorskip("labflow_keithley.driver")

    async def main(sim: Any, marlin: Marlin) -> None:
        # The bench routine: touch off near the glass corners, as a user stepping Z by
        # 0.01 mm would see it (every tip down), and record them.
        g = sim.slide.glass_mm
        corners = [(g[0] + 3, g[1] + 3), (g[2] - 3, g[1] + 3), (g[0] + 3, g[3] - 3),
                   (g[2] - 3, g[3] - 3)]
        entries = []
        for i, (x, y) in enumerate(corners):
            tips = sim.head.tip_positions(marlin.command_for(Pose(x, y, 0.0)))
            z = np.floor(sim.gantry.surface_at(tips).min() * 100) / 100
            entries.append({"label": f"touch-{i}", "x": x, "y": y, "z": float(z), "yaw": 0.0})
        points.write_text(yaml.safe_dump({"points": entries}))
        marlin.surface = SurfaceMap.fit(load_points(points), "bilinear")
        tilt = np.ptp([e["z"] for e in entries])
        assert tilt > 0.05  # a tilted slide: one height would not do

        def pressed() -> float:
            """The truth right after a touchdown: every tip down, and how far it pressed."""
            state = sim.gantry.probe()
            assert state.closed, "the tips are not all down"
            return state.overtravel_mm

        # Trusting the map on bare glass, 2 mm further in than the touch-offs.
        inner = [(x + (2 if x < 60 else -2), y + (2 if y < 45 else -2)) for x, y in corners]
        presses = []
        for x, y in inner:
            await marlin.move_to(Pose(x, y, 0.0))
            assert (await marlin.touchdown()).ok
            presses.append(pressed())
            await marlin.lift()
        # Sensing the current on the corner films of the array.
        meter = meter_module.Keithley2400(sim.addresses["keithley"], current_range_A=1e-6,
                                          mode="point")
        await meter.open()
        try:
            onset = CurrentOnset(meter, bias_v=10.0)
            for pose in corner_contacts(sim.slide.film_set().films):
                await marlin.move_to(pose)
                contact = await marlin.touchdown(sensor=onset)
                assert contact.ok, contact.reason
                presses.append(pressed())
                await marlin.lift()
        finally:
            await meter.make_safe()
            await meter.close()
        assert all(0 < p <= MAX_OVERTRAVEL_MM for p in presses), presses
        touched = sim.events("touchdown")
        assert len(touched) == 8 and [e["film"] for e in touched[:4]] == [None] * 4
        assert all(e["film"] for e in touched[4:])
        lifts = sim.events("lift")
        assert max(e["max_overtravel_mm"] for e in lifts) <= MAX_OVERTRAVEL_MM
        assert not sim.events("overtravel") and not sim.slide.damage

    with_lab(main, {"seed": 7})


def test_pivot_transfer_lands_contacts_where_intended():
    async def main(sim: Any, marlin: Marlin) -> None:
        assert marlin.arm.r0 == sim.head.r0_mm == 25.0
        films = sim.slide.film_set().films
        poses = [p for f in films[::3] if (p := contact_pose(f)) is not None]
        assert len(poses) >= 6 and np.ptp([p.theta_deg for p in poses]) > 10
        for pose in poses:
            await marlin.move_to(pose)
            landed = sim.gantry.probe().pose
            assert np.hypot(landed.x - pose.x, landed.y - pose.y) < 0.05
            assert landed.theta_deg == pytest.approx(pose.theta_deg)
            assert (await marlin.position()).x == pytest.approx(pose.x)

    with_lab(main, {"seed": 3, "bench": "ideal"}, surface_z_mm=1.0)  # exact placement


def test_emergency_stop_halts_the_gantry_mid_move():
    async def main(sim: Any, marlin: Marlin) -> None:
        moving = asyncio.ensure_future(marlin.move_to(Pose(140.0, 100.0, 0.0)))
        await asyncio.sleep(0.5)
        await marlin.stop()
        with pytest.raises(MarlinError, match="emergency stop"):
            await moving
        await asyncio.sleep(0.5)
        x, y, _, _ = sim.gantry.position()
        assert 5.0 < x < 130.0 and not sim.gantry.moving  # stopped where it was
        assert not marlin.homed
        with pytest.raises(NotHomedError):
            await marlin.move_to(Pose(10.0, 10.0, 0.0))

    with_lab(main)


def test_home_on_open_starts_the_run_from_a_known_position():
    async def run() -> tuple[bool, bool, Pose]:
        sim = labs.make_lab(truth_maps=False, seed=5)
        await sim.open()
        try:
            plain = Marlin(port=sim.addresses["marlin"])
            await plain.open()
            plain_homed = plain.homed
            await plain.close()
            homing = Marlin(port=sim.addresses["marlin"], home_on_open=True)
            await homing.open()
            homed, where = homing.homed, await homing.position()
            await homing.close()
            return plain_homed, homed, where
        finally:
            await sim.close()

    results: list = []

    async def main() -> None:
        results.extend(await run())

    run_sim(main)
    plain_homed, homed, where = results
    assert not plain_homed and homed
    assert abs(where.x) < 1e-6 and abs(where.y) < 1e-6


def test_press_goes_further_but_never_past_the_overtravel_limit():
    """Marlin.press: a made contact pressed deeper, as the gantry's truth measures it, and
    clipped at the touchdown's surface minus MAX_OVERTRAVEL_MM however far it is asked."""

    async def main(sim: Any, marlin: Marlin) -> None:
        pose = Pose(*sim.slide.films[4].center, 20.0)
        tips = sim.head.tip_positions(marlin.command_for(pose))
        marlin.params.surface_z_mm = float(sim.gantry.surface_at(tips).max())  # exact here
        await marlin.move_to(pose)
        contact = await marlin.touchdown()
        assert contact.ok
        depths = [sim.gantry.probe().overtravel_mm]
        pressed = await marlin.press(contact, 0.06)
        depths.append(sim.gantry.probe().overtravel_mm)
        deepest = await marlin.press(pressed, 5.0)
        depths.append(sim.gantry.probe().overtravel_mm)
        again = await marlin.press(deepest, 0.06)  # at the limit already: stays
        depths.append(sim.gantry.probe().overtravel_mm)
        await marlin.lift()
        assert depths[0] == pytest.approx(0.05, abs=0.002)
        assert depths[1] == pytest.approx(0.11, abs=0.002)
        assert depths[2] == pytest.approx(MAX_OVERTRAVEL_MM, abs=0.002)
        assert depths[3] == pytest.approx(depths[2], abs=1e-9) and again.z_mm == deepest.z_mm
        assert deepest.z_mm == pytest.approx(contact.surface_mm - MAX_OVERTRAVEL_MM)
        assert not [e for e in sim.events("overtravel")]  # nothing was damaged

    with_lab(main, surface_z_mm=1.0)
