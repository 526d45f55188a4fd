"""A real bench's errors, each on its own, through the simulator's physics (``realism``).

Each test opens a lab on ``bench: ideal`` with one error set, moves or places the head as a
bench would, and checks where the physics put the contact, the tips, the slide or the light
against the geometry worked out here by hand.
"""

from __future__ import annotations

import asyncio
import json
import math
from pathlib import Path

import numpy as np
import pytest

from labflow.geometry import Pose
from labflow_sim.config import SimConfig
from labflow_sim.gantry import plan_block
from labflow_sim.realism import TABLE, BenchConfig, Contact


def only(**errors) -> dict:
    return {"bench": {"preset": "ideal", **errors}}


def _command(lab, x: float, y: float, yaw: float) -> np.ndarray:
    """A machine position (X, Y, Z up high, A) whose nominal contact is at (x, y, yaw)."""
    c = lab.head.arm.command_for(Pose(x, y, yaw))
    return np.array([c.x, c.y, 10.0, c.theta_deg])


async def _move_to(lab, target: np.ndarray) -> None:
    await lab.gantry.run(plan_block(lab.gantry.position(), target, None, lab.marlin.model))


def test_an_arm_length_error_lands_the_contact_where_the_geometry_says(run_lab):
    async def body(lab):
        lab.gantry.place(_command(lab, 60.0, 45.0, 40.0))
        return lab.gantry.probe().pose

    pose = run_lab(body, **only(arm_length_error_mm=0.4))
    # The pivot is where the nominal arm puts it; the arm is 0.4 mm longer along its own
    # direction (sin t, -cos t) at yaw t.
    t = math.radians(40.0)
    assert pose.x == pytest.approx(60.0 + 0.4 * math.sin(t), abs=1e-9)
    assert pose.y == pytest.approx(45.0 - 0.4 * math.cos(t), abs=1e-9)
    assert pose.theta_deg == pytest.approx(40.0)


def test_a_yaw_zero_offset_turns_the_arm_and_the_line(run_lab):
    async def body(lab):
        lab.gantry.place(_command(lab, 60.0, 45.0, 30.0))
        return lab.gantry.probe().pose, lab.head.r0_mm

    pose, r0 = run_lab(body, **only(yaw_zero_offset_deg=1.0))
    t0, t1 = math.radians(30.0), math.radians(31.0)
    assert pose.theta_deg == pytest.approx(31.0)
    assert pose.x == pytest.approx(60.0 + r0 * (math.sin(t1) - math.sin(t0)), abs=1e-9)
    assert pose.y == pytest.approx(45.0 - r0 * (math.cos(t1) - math.cos(t0)), abs=1e-9)


def test_a_contact_line_offset_shifts_the_midpoint_along_the_line(run_lab):
    async def body(lab):
        lab.gantry.place(_command(lab, 60.0, 45.0, 25.0))
        state = lab.gantry.probe()
        return state.pose, state.a, state.b

    pose, a, b = run_lab(body, **only(contact_line_offset_mm=-0.2))
    t = math.radians(25.0)
    assert [pose.x, pose.y] == pytest.approx([60.0 - 0.2 * math.cos(t), 45.0 - 0.2 * math.sin(t)])
    assert (a + b) / 2 == pytest.approx([pose.x, pose.y])


def test_axis_scale_and_non_orthogonality_move_the_carriage(run_lab):
    async def body(lab):
        lab.gantry.place(np.array([50.0, 40.0, 10.0, 0.0]))
        return lab.gantry.probe().pose, lab.head.r0_mm

    pose, r0 = run_lab(body, **only(x_scale_pct=0.3, y_scale_pct=-0.2,
                                    xy_nonorthogonality_deg=0.15))
    a = math.radians(0.15)
    # Yaw 0: the contact is at the carriage (the pivot is r0 above it, the arm r0 back down).
    assert pose.x == pytest.approx(50.0 * 1.003 + 40.0 * 0.998 * math.sin(a), abs=1e-9)
    assert pose.y == pytest.approx(40.0 * 0.998 * math.cos(a), abs=1e-9)


def test_backlash_shows_only_on_a_reversal(run_lab):
    async def body(lab):
        out = []
        for x in (40.0, 50.0, 45.0, 35.0, 45.0):  # +, +, reverse, -, reverse
            await _move_to(lab, np.array([x, 30.0, 10.0, 0.0]))
            out.append(lab.gantry.probe().pose.x - x)
        return out

    errors = run_lab(body, **only(backlash_x_mm=0.06))
    assert errors == pytest.approx([0.0, 0.0, 0.06, 0.06, 0.0], abs=1e-12)


def test_the_probe_height_drifts_with_time_at_the_drawn_rate(run_lab):
    async def body(lab):
        tips = lab.head.tip_positions(Pose(60.0, 45.0, 0.0))
        surface = lab.gantry.surface_at(tips)
        lab.gantry.place(np.array([60.0, 45.0, surface.min() - 0.010, 0.0]))  # 10 um pressed
        before = lab.gantry.probe()
        await asyncio.sleep(1800.0)
        after = lab.gantry.probe()
        return before, after, surface.min()

    before, after, floor = run_lab(body, **only(z_drift_um_per_h=30.0))
    assert before.closed and before.z == pytest.approx(floor - 0.010, abs=1e-9)
    # Half an hour at 30 um/h: 15 um up, past the 10 um the tips were pressed: the circuit opens.
    assert after.z - before.z == pytest.approx(0.015, rel=1e-6)
    assert not after.closed


def _campaign(run_lab, tmp_path: Path, **bench):
    async def body(lab):
        await lab.present("s0")
        await lab.load("s0")
        await lab.present("s1")
        imaged = lab._presented["s1"]
        await lab.load("s1")
        film = imaged.films[0]
        placed = []
        for exchange in (False, True):
            centre = film.center
            if exchange:  # where the film's centre is on the bed
                centre = lab.gantry.exchange.to_bed(centre[None])[0]
            lab.gantry.place(_command(lab, float(centre[0]), float(centre[1]), 0.0))
            placed.append(lab.gantry.probe().pose)
        return film.center, placed

    config = SimConfig.model_validate({"slide": {"rows": 2, "cols": 3}, **bench})

    async def main():
        from labflow_sim.lab import SimLab

        async with SimLab(config, truth_dir=tmp_path, truth_maps=False,
                          slide_exchange_s=1.0) as lab:
            return await body(lab)

    from labflow.clock import SimClock

    return SimClock(1e5).run(main)


def test_an_exchange_moves_the_slide_by_the_recorded_pose(run_lab, tmp_path):
    centre, (at_imaged, at_bed) = _campaign(
        run_lab, tmp_path, **only(exchange_shift_mm=0.4, exchange_rotation_deg=1.0))
    doc = json.loads((tmp_path / "bench.json").read_text())
    # Each loaded slide was exchanged, the one the lab opened with too, each by its own pose.
    first, ex = doc["exchanges"]
    assert (first["batch"], first["seed"], ex["batch"], ex["seed"]) == ("s0", 0, "s1", 1)
    assert first["dx_mm"] != ex["dx_mm"]
    assert 0 < max(abs(ex["dx_mm"]), abs(ex["dy_mm"])) <= 0.4
    assert 0 < abs(ex["rotation_deg"]) <= 1
    # Commanded at the film's imaged centre, the contact lands off it on the slide: by the
    # exchange undone (rotation about the glass centre, then the shift).
    t = math.radians(ex["rotation_deg"])
    c = np.array(ex["center_mm"])
    undo = np.array([[math.cos(t), math.sin(t)], [-math.sin(t), math.cos(t)]])  # R^-1
    expect = c + undo @ (centre - c - [ex["dx_mm"], ex["dy_mm"]])
    assert [at_imaged.x, at_imaged.y] == pytest.approx(expect, abs=1e-9)
    assert at_imaged.theta_deg == pytest.approx(-ex["rotation_deg"])
    # Commanded where the recorded pose put the centre on the bed, it lands on the centre.
    assert [at_bed.x, at_bed.y] == pytest.approx(centre, abs=1e-9)


def test_the_led_intensity_falls_with_on_time(run_lab, line_host):
    async def body(lab):
        leds = await line_host.connect(lab, "leds")
        loop = asyncio.get_running_loop()
        assert await leds.ask("ON 1") == "OK"
        await asyncio.sleep(7200.0)  # two hours lit
        lit = lab.leds.intensity(loop.time()), lab.leds.illumination(loop.time())
        assert await leds.ask("OFF 1") == "OK"
        await asyncio.sleep(3600.0)  # an hour dark ages nothing
        dark = lab.leds.intensity(loop.time())
        assert await leds.ask("ON 1") == "OK"
        await asyncio.sleep(5.0)
        again = lab.leds.illumination(loop.time())
        leds.close()
        return lit, dark, again

    (intensity, light), dark, again = run_lab(body, **only(led_loss_pct_per_h=0.5))
    assert intensity == pytest.approx(1 - 2 * 0.005, abs=1e-6)
    assert light == pytest.approx(0.25 * (1 - 2 * 0.005), abs=1e-6)  # a quarter, aged
    assert dark == pytest.approx(intensity, abs=1e-9)
    assert again == pytest.approx(0.25 * (1 - 0.005 * (7205 / 3600)), abs=1e-5)


def test_contacts_are_log_normal_with_a_few_poor_that_pressing_further_fixes():
    errors = BenchConfig(preset="realistic").draw(7)
    rng = np.random.default_rng(1)
    contacts = [Contact.draw(errors, rng) for _ in range(20000)]
    good = np.array([c.ohm for c in contacts if not c.poor])
    poor = [c for c in contacts if c.poor]
    assert np.median(good) == pytest.approx(2000.0, rel=0.03)
    assert len(poor) / len(contacts) == pytest.approx(0.03, abs=0.005)
    # A four-point reading barely sees a good contact; a poor one reads low and scatters.
    g_film = 5e-9
    good_one = next(c for c in contacts if not c.poor)
    assert good_one.reading(g_film, rng) == pytest.approx(g_film, rel=1e-4)
    reads = np.array([poor[0].reading(g_film, rng) for _ in range(500)])
    assert reads.mean() < 0.8 * g_film and reads.std() > 0.1 * reads.mean()
    # Pressing 0.05 mm further than it first rested fixes most of them; less fixes none.
    for c in poor:
        c.settle(0.03)
        c.settle(0.07)
    assert all(c.poor for c in poor)
    for c in poor:
        c.settle(0.08)
    fixed = sum(not c.poor for c in poor) / len(poor)
    assert 0.7 < fixed < 0.9


def test_a_touchdown_is_recorded_with_what_it_really_did(tmp_path):
    from labflow.clock import SimClock
    from labflow_sim.lab import SimLab

    config = SimConfig.model_validate({"slide": {"rows": 2, "cols": 3},
                                       **only(arm_length_error_mm=0.4, contact_median_ohm=2e3)})

    async def main():
        async with SimLab(config, truth_dir=tmp_path, truth_maps=False) as lab:
            film = lab.slide.films[-1]
            cx, cy = (float(v) for v in film.center)
            above = _command(lab, cx, cy, 40.0)
            await _move_to(lab, above)
            state = lab.gantry.probe()
            under = lab.gantry.surface_at(lab.head.tips_for(state.pose))
            floor, top = under.min(), under.max()
            await _move_to(lab, np.append(above[:2], [floor - 0.02, 40.0]))
            pressed = lab.gantry.probe()
            g_dark, _ = lab.slide.conductance_along(pressed.a, pressed.b)
            read = lab.conductance(asyncio.get_running_loop().time())
            await _move_to(lab, above)
            return film, (cx, cy), pressed, float(g_dark), read, top - floor

    film, (cx, cy), pressed, g_dark, read, tilt = SimClock(1e5).run(main)
    # No run stored a measurement here: the line is written as the lab closes, unnamed.
    (line,) = [json.loads(t) for t in (tmp_path / "contacts.jsonl").read_text().splitlines()]
    t = math.radians(40.0)
    actual = [cx + 0.4 * math.sin(t), cy - 0.4 * math.cos(t), 40.0]
    assert line["film"] == film.id and line["pose"] is None and "slide" not in line
    assert line["intended"] == pytest.approx([cx, cy, 40.0], abs=1e-9)
    assert line["actual"] == pytest.approx(actual, abs=1e-9)
    assert line["actual"] == pytest.approx(pressed.pose.as_list(), abs=1e-12)
    a, b = pressed.pose.endpoints(4.5)
    assert line["edge_margin_mm"] == pytest.approx(film.region.clearance(a, b))
    assert line["edge_margin_mm"] > 0.3
    offset = np.array(line["film_offset_true"])
    assert np.linalg.norm(offset - np.array(actual[:2]) + film.center) < 0.3  # area centroid
    # Pressed 0.02 mm past the lowest tip's surface: the highest tip is pressed the most.
    assert line["overtravel_mm"] == pytest.approx(0.02 + tilt, abs=1e-6)
    assert line["contact_ohm"] > 0 and line["poor"] is False and line["intensity"] == 1.0
    # Four-point: the 2 kOhm contact is all but invisible against the film.
    assert read == pytest.approx(g_dark, rel=1e-6)
    bench = json.loads((tmp_path / "bench.json").read_text())
    assert bench["errors"]["arm_length_error_mm"] == 0.4 and bench["exchanges"] == []


def test_a_realistic_bench_is_drawn_in_range_per_seed_and_overrides_fix_one_error():
    a, b = BenchConfig().draw(3), BenchConfig().draw(4)
    assert a != b and BenchConfig().draw(3) == a
    for name, (lo, hi, fixed, _) in TABLE.items():
        value = getattr(a, name)
        assert lo <= value <= hi, name
        if fixed is not None:
            assert value == fixed
    assert 10 <= abs(a.z_drift_um_per_h) <= 40
    assert 0.02 <= a.backlash_x_mm <= 0.08
    pinned = BenchConfig(arm_length_error_mm=-0.1).draw(3)
    assert pinned.arm_length_error_mm == -0.1
    assert pinned.summary() | {"arm_length_error_mm": a.arm_length_error_mm} == a.summary()
    assert set(BenchConfig(preset="ideal").draw(3).summary().values()) == {0.0}


def test_the_fixtures_marks_are_detected_with_the_configured_noise(camera):
    from labflow_sim.fixtures import point_pairs

    exact = point_pairs(camera.model, 200, seed=5)
    noisy = point_pairs(camera.model, 200, seed=5, mark_noise_px=0.3)
    assert np.array_equal(exact.robot_mm, noisy.robot_mm)
    rms = float(np.sqrt(np.mean((noisy.image_px - exact.image_px) ** 2)))
    assert rms == pytest.approx(0.3, rel=0.1)


@pytest.mark.parametrize(("bench", "says"), [
    ("{arm_length_error_mm: 0.5}",
     "devices.lab.params.bench.arm_length_error_mm: Input should be less than or equal to 0.4"),
    ("{preset: ideal, backlash_mm: 0.05}", "unknown key 'backlash_mm'"),
    ("perfect", "devices.lab.params.bench.preset: Input should be 'realistic' or 'ideal'"),
])
def test_labflow_check_refuses_a_bad_override_in_one_line(tmp_path, capsys, bench, says):
    from labflow.cli import main

    root = Path(__file__).resolve().parents[2]
    text = (root / "recipes" / "photoconductivity.yaml").read_text()
    assert "bench: realistic" in text
    text = text.replace("bench: realistic", f"bench: {bench}")
    path = tmp_path / "recipe.yaml"
    path.write_text(text)
    assert main(["check", str(path)]) != 0
    err = capsys.readouterr().err.strip()
    line = next(i for i, t in enumerate(text.splitlines(), 1) if "bench:" in t)
    assert len(err.splitlines()) == 1 and f"recipe.yaml:{line}: " in err and says in err
