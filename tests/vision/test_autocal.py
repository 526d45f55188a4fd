"""``calibrate --auto`` on the simulated lab: the Marlin driver over its pty, the bed camera.

One lab with known kinematic errors (bench overrides; the truth read back from ``bench.json``)
is calibrated once; the tests then check the fit against the truth and where contacts land
with the arm model on, off, and with its backlash compensation off.
"""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from labflow import clock as clocks
from labflow.errors import UsageError
from labflow.geometry import Pose
from labflow.kinematics import ArmModel
from labflow_marlin.driver import EnvelopeError, Marlin
from labflow_sim.lab import SimCameraDevice, SimLab, lab_config
from labflow_vision import autocal
from labflow_vision.calibration import Calibration
from labflow_vision.pipeline import SIM_BENCH, load_calibration

BENCH = {"preset": "ideal", "x_scale_pct": 0.25, "y_scale_pct": -0.2,
         "xy_nonorthogonality_deg": 0.1, "backlash_x_mm": 0.06, "backlash_y_mm": 0.04,
         "arm_length_error_mm": 0.4, "yaw_zero_offset_deg": -0.8,
         "contact_line_offset_mm": 0.15, "mark_noise_px": 0.3}
TRUTH_NAMES = {"x_scale_pct": "x_scale_pct", "y_scale_pct": "y_scale_pct",
               "xy_skew_deg": "xy_nonorthogonality_deg", "backlash_x_mm": "backlash_x_mm",
               "backlash_y_mm": "backlash_y_mm", "arm_length_error_mm": "arm_length_error_mm",
               "yaw_zero_deg": "yaw_zero_offset_deg",
               "contact_line_offset_mm": "contact_line_offset_mm"}
# Film-like targets over the slide, at yaws across the envelope.
TARGETS = [Pose(x, y, yaw) for x in (32.0, 60.0, 88.0) for y in (26.0, 62.0)
           for yaw in (0.0, 35.0)]


async def _landed(lab: SimLab, marlin: Marlin, cal: Calibration, model: ArmModel | None,
                  from_plus: bool) -> list[float]:
    """How far (mm) each target's contact truly lands from it: the target seen through the
    bed camera (true projection), mapped by the calibration, moved to with ``model``, every
    last move coming from the + side (from_plus) or the - side."""
    marlin.set_kinematics(model)
    errors = []
    for target in TARGETS:
        px = lab.bed_camera.model.robot_to_pixel(np.array([[target.x, target.y]]), 1.0)
        x, y = cal.to_mm(px)[0]
        step = 1.5 if from_plus else -1.5
        await marlin.move_to(Pose(x + step, y + step, target.theta_deg))
        await marlin.move_to(Pose(x, y, target.theta_deg))
        p = lab.gantry.pos
        true = lab.gantry.mechanics.contact(p[0], p[1], p[3])
        errors.append(math.hypot(true.x - target.x, true.y - target.y))
    return errors


@pytest.fixture(scope="module")
def session(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    truth_dir = tmp_path_factory.mktemp("truth")
    lens = load_calibration(SIM_BENCH)
    out: dict[str, Any] = {}

    async def main() -> None:
        lab = SimLab(lab_config(seed=0, bench=BENCH), truth_dir, truth_maps=False)
        await lab.open()
        try:
            marlin = Marlin(port=lab.addresses["marlin"], surface_z_mm=1.0)
            await marlin.open()
            camera = SimCameraDevice(lab.addresses["bed_camera"])
            await camera.open()
            settings = autocal.AutoSettings(lens.intrinsics, lens, sightings=20)
            cal = await autocal.calibrate_devices(camera, marlin, settings)
            model = ArmModel.from_dict(cal.kinematics)
            out["cal"] = cal
            out["recheck"] = await autocal.still_valid(camera, marlin, cal, settings)
            stale = dataclasses.replace(cal, kinematics={**cal.kinematics,
                                                         "arm_length_error_mm": 0.2})
            out["recheck_stale"] = await autocal.still_valid(camera, marlin, stale, settings)
            out["on"] = await _landed(lab, marlin, cal, model, True)
            out["on_minus"] = await _landed(lab, marlin, cal, model, False)
            out["off"] = await _landed(lab, marlin, cal, None, True)
            no_backlash = dataclasses.replace(model, backlash_x_mm=0.0, backlash_y_mm=0.0)
            out["no_backlash"] = await _landed(lab, marlin, cal, no_backlash, True)
            marlin.set_kinematics(model)
            edge = model.contact_for(Pose(0.03, 40.0, 10.0))  # X 0.03 less the backlash: < 0
            out["edge_problem"] = marlin.check_pose(edge)
            out["edge_nominal"] = Marlin(port="unused").check_pose(edge)
            before = lab.gantry.pos.copy()
            try:
                await marlin.move_to(edge)
            except EnvelopeError as exc:
                out["edge_refused"] = str(exc)
            out["edge_moved"] = bool(np.any(lab.gantry.pos != before))
            await marlin.close()
        finally:
            await lab.close()
        out["truth"] = json.loads((truth_dir / "bench.json").read_text())["errors"]

    clocks.SimClock(math.inf).run(main)
    return out


def test_the_fit_recovers_every_kinematic_error_within_its_uncertainty(session):
    k, truth = session["cal"].kinematics, session["truth"]
    for name, truth_name in TRUTH_NAMES.items():
        sd = k["sd"][name]
        assert 0 < sd < 0.1, (name, sd)  # an estimate, not a shrug
        assert abs(k[name] - truth[truth_name]) <= 4 * sd, (name, k[name], truth[truth_name], sd)
    report = session["cal"].report
    assert report["held_out_tips"] > 0 and report["held_out_rms_mm"] < 0.05


def test_the_camera_map_is_metric_and_matches_the_bed(session):
    # The plate gives the scale: the map's centre scale is the true camera's, to 0.05 %.
    cal = session["cal"]
    assert cal.kinematics is not None and cal.report["method"] == "auto"
    from labflow_sim.render import SimCamera
    from labflow_sim.slide import Slide

    truth = SimCamera(Slide.generate(seed=0)).model
    pts = np.array([[25.0, 20.0], [95.0, 20.0], [95.0, 70.0], [25.0, 70.0]])
    mapped = cal.to_mm(truth.robot_to_pixel(pts, 1.0))
    span_true = np.linalg.norm(pts[2] - pts[0])
    assert abs(np.linalg.norm(mapped[2] - mapped[0]) / span_true - 1) < 5e-4


def test_with_the_arm_model_contacts_land_where_intended(session):
    assert max(session["on"]) < 0.05, session["on"]
    assert max(session["on_minus"]) < 0.05, session["on_minus"]


def test_without_the_arm_model_a_0_4_mm_arm_error_puts_contacts_off(session):
    assert min(session["off"]) > 0.1, session["off"]


def test_without_backlash_compensation_approaches_from_plus_land_off(session):
    # Every last move goes towards -, so each axis trails by its backlash (0.06, 0.04 mm).
    assert np.median(session["no_backlash"]) > 0.05, session["no_backlash"]
    assert np.median(session["no_backlash"]) > np.median(session["on"]) + 0.03


def test_the_envelope_check_covers_the_backlash_compensated_command(session):
    assert session["edge_nominal"] == ""  # the nominal arm would send X > 0
    assert "outside the envelope" in session["edge_problem"]
    assert "nothing was sent" in session["edge_refused"] and not session["edge_moved"]


# --- bad input ------------------------------------------------------------------------------


def _sighting(yaw: float, lag: tuple[int, int], seen: bool = True) -> autocal.Sighting:
    return autocal.Sighting((50.0, 40.0, yaw), lag, np.zeros((4, 2)) if seen else None)


def test_too_few_sightings_are_refused_naming_the_count():
    few = [_sighting(y, (i % 2, i % 2)) for i, y in enumerate((0, 14, 27, 40, 0))]
    with pytest.raises(autocal.CalibrationFailed, match="5 tip sightings are too few"):
        autocal.check_sightings(few)


def test_tips_not_visible_are_named():
    frames = [_sighting(0, (0, 0), seen=i < 3) for i in range(12)]
    with pytest.raises(autocal.CalibrationFailed, match="not visible in 9 of 12 frames"):
        autocal.check_sightings(frames)


def test_one_yaw_or_one_approach_side_cannot_pin_the_arm():
    one_yaw = [_sighting(0, (i % 2, i % 2)) for i in range(10)]
    with pytest.raises(autocal.CalibrationFailed, match="1 yaw"):
        autocal.check_sightings(one_yaw)
    one_side = [_sighting((0, 14, 27)[i % 3], (1, i % 2)) for i in range(10)]
    with pytest.raises(autocal.CalibrationFailed, match="X from the same side"):
        autocal.check_sightings(one_side)


def test_the_kinematics_section_round_trips_and_a_damaged_one_is_refused(session, tmp_path):
    path = session["cal"].save(tmp_path / "cal.json")
    again = Calibration.load(path)
    assert again.kinematics == json.loads(path.read_text())["kinematics"]
    marlin = Marlin(port="unused", kinematics=str(path))
    assert marlin.kinematics == ArmModel.from_dict(session["cal"].kinematics)
    doc = json.loads(path.read_text())
    doc["kinematics"]["arm_length_error_mm"] = "long"
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps(doc))
    with pytest.raises(UsageError, match="damaged"):
        Calibration.load(bad)
    with pytest.raises(UsageError, match="no 'kinematics' section"):
        Marlin(port="unused", kinematics=str(Path(__file__).parents[2] / "plugins"
                                             / "labflow_vision" / "sim_bench.json"))


def test_a_cached_calibration_is_kept_only_while_fresh_sightings_agree(session):
    limit = autocal.recheck_limit(session["cal"])
    assert limit < 0.1
    assert session["recheck"] is not None and session["recheck"] < limit
    assert session["recheck_stale"] > limit  # the arm really is 0.4 mm longer, not 0.2


def test_the_plate_calibrate_assumes_is_the_simulated_bench_plate():
    from labflow_sim import bedmarks

    plate = autocal.DotPlate()
    assert np.array_equal(plate.points(), bedmarks.plate_points())
    assert plate.z_mm == bedmarks.PLATE_Z_MM


def _synthetic_sightings(arm: ArmModel, shuffle: bool = False
                         ) -> tuple[list[autocal.Sighting], Any]:
    """Exact sightings through the simulated camera (its truth: tests only), no rendering."""
    from labflow.kinematics import PivotArm
    from labflow_sim.render import SimCamera
    from labflow_sim.slide import Slide
    from labflow_vision.calibration import Intrinsics

    cam = SimCamera(Slide.generate(seed=0)).model
    plate = autocal.DotPlate()
    dots = cam.robot_to_pixel(plate.points(), plate.z_mm)
    unseen = np.full_like(dots, np.nan)  # the plate read in the first frame only: quicker
    out = []
    for k, (pose, lag_x, lag_y) in enumerate(autocal.targets((9.0, 13.0, 110.0, 77.0), 12)):
        cmd = PivotArm(25.0).command_for(pose)
        tips = autocal.tip_positions(arm, np.array([cmd.as_list()]),
                                     np.array([[lag_x, lag_y]], float), 4.5, 4)[0]
        out.append(autocal.Sighting((cmd.x, cmd.y, cmd.theta_deg), (lag_x, lag_y),
                                    cam.robot_to_pixel(tips, 3.0), dots if k == 0 else unseen))
    if shuffle:  # every frame's tips paired with another frame's command
        tips = [s.tips_px for s in out]
        for s, t in zip(out, tips[5:] + tips[:5], strict=True):
            s.tips_px = t
    return out, Intrinsics(cam.K, cam.dist, cam.size)


def test_exact_sightings_give_the_exact_arm_and_mismatched_ones_are_refused():
    arm = ArmModel(25.0, 0.2, -0.1, 0.05, 0.03, 0.07, -0.3, 0.6, 0.1)
    sightings, lens = _synthetic_sightings(arm)
    fit = autocal.solve(sightings, lens, autocal.DotPlate(), 25.0, 4.5, 3.0)
    for name in TRUTH_NAMES:
        assert getattr(fit.arm, name) == pytest.approx(getattr(arm, name), abs=1e-5), name
    wrong, lens = _synthetic_sightings(arm, shuffle=True)
    with pytest.raises(autocal.CalibrationFailed, match="calibration failed: .*nothing was"):
        autocal.solve(wrong, lens, autocal.DotPlate(), 25.0, 4.5, 3.0)


def test_the_sightings_are_visited_in_an_order_quick_to_travel():
    """The Halton set jumps across the field and the yaws; the visiting order (every pose
    once, from where the head is) takes far less travel, by the robot's own motion model."""
    from labflow_marlin.driver import motion_model

    model = motion_model(Marlin.Params(port="unused"))
    arm = autocal.PivotArm(25.0)
    poses = [p for p, _, _ in autocal.targets((0.0, 0.0, 120.0, 90.0), 16)]
    commands = np.array([[0.0, 0.0, 0.0]] + [arm.command_for(p).as_list() for p in poses])
    times = model.time_matrix(commands)
    order = autocal.travel_order(times)
    assert order[0] == 0 and sorted(order) == list(range(17))

    def path(o):
        return sum(times[a, b] for a, b in zip(o[:-1], o[1:], strict=True))

    assert path(order) < 0.75 * path(list(range(17))), (path(order), path(list(range(17))))
