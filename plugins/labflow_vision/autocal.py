"""Automatic calibration: the bed camera sights the probe's tips, no hand-taught pairs.

The robot moves the probe to commanded positions over the field at several yaws, each
approached from a chosen side per axis (so backlash shows), and the bed camera sights the
four tips' markers (sub-pixel centroids) and a fiducial plate fixed on the bed (black dots
on a printed pitch: the length standard, since the gantry's own steps/mm are what may be
wrong). One least-squares fit takes every sighting and every dot at once:

* the camera's pose over the bed (6: rotation and offset, through the lens intrinsics of a
  board calibration), so the pixel -> robot map at any height follows;
* where the plate lies on the bed (3: shift and rotation; only its pitch is known);
* the arm model (:class:`labflow.kinematics.ArmModel`, 8: X/Y scale, skew, backlash X/Y, arm
  length, yaw zero, contact-line offset).

The robot frame is the gantry's own: its origin and X axis are the machine's, its scale the
plate's. Each estimate's 1-sigma comes from the fit's covariance; held-out sightings (every
``HOLD_OUT``-th, left out of a separate fit) give the residuals a new contact would see.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from labflow.errors import UsageError
from labflow.geometry import Pose
from labflow.kinematics import ARM_FIELDS, ArmModel, PivotArm
from labflow_vision.calibration import Calibration, Intrinsics

MIN_SIGHTINGS = 8  # 8 arm parameters and the camera's pose: fewer cannot pin them
HOLD_OUT = 4  # every 4th sighting is also held out to check the fit
APPROACH_MM = 1.0  # the last move into a sighting is this long on each axis
MAX_RMS_PX = 1.5  # a converged fit explains the sightings to about the marks' noise
KIN_LIMITS = {  # a fit beyond these has not converged to a real bench
    "x_scale_pct": 3.0, "y_scale_pct": 3.0, "xy_skew_deg": 2.0, "backlash_x_mm": 1.0,
    "backlash_y_mm": 1.0, "arm_length_error_mm": 3.0, "yaw_zero_deg": 5.0,
    "contact_line_offset_mm": 2.0,
}
_KIN = tuple(ARM_FIELDS)


class CalibrationFailed(UsageError):
    """The sightings cannot give a calibration (too few, not seen, no convergence): nothing
    is written. ``labflow calibrate --auto`` exits 2 with this line."""


@dataclass(frozen=True)
class DotPlate:
    """A fiducial plate: dot centres in its own frame (mm), printed to ``pitch_mm``; the
    plate's top at ``z_mm``. The defaults are the simulated bench's plate."""

    columns_mm: tuple[float, ...] = (12.0, 15.0, 18.0, 102.0, 105.0, 108.0)
    rows_mm: tuple[float, ...] = tuple(18.0 + 3.0 * k for k in range(19))
    z_mm: float = 1.0

    def points(self) -> np.ndarray:
        return np.array([(x, y) for x in self.columns_mm for y in self.rows_mm])


@dataclass
class Sighting:
    """One look at the tips: the machine command, the lag flags (1: the last move on that
    axis went towards -) and the tips' raw pixels (tips, 2), or None if not all were seen."""

    command: tuple[float, float, float]
    lag: tuple[int, int]
    tips_px: np.ndarray | None
    dots_px: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))  # NaN: not found


# --- detection --------------------------------------------------------------------------------


def _blobs(score: np.ndarray, threshold: float, min_area: int, max_area: int
           ) -> list[tuple[np.ndarray, int]]:
    """Score-weighted centroids (x, y) and areas of the connected blobs above ``threshold``."""
    import cv2

    mask = (score > threshold).astype(np.uint8)
    n, labels, stats, _ = cv2.connectedComponentsWithStats(mask, connectivity=8)
    out = []
    for k in range(1, n):
        x, y, w, h, area = stats[k]
        if not min_area <= area <= max_area:
            continue
        pad = 3
        y0, y1 = max(y - pad, 0), min(y + h + pad, score.shape[0])
        x0, x1 = max(x - pad, 0), min(x + w + pad, score.shape[1])
        wgt = np.clip(score[y0:y1, x0:x1], 0, None).astype(float)
        near = cv2.dilate((labels[y0:y1, x0:x1] == k).astype(np.uint8), np.ones((5, 5)))
        wgt *= near
        total = wgt.sum()
        if total <= 0:
            continue
        yy, xx = np.mgrid[y0:y1, x0:x1]
        out.append((np.array([(wgt * xx).sum() / total, (wgt * yy).sum() / total]), int(area)))
    return out


def find_tips(image: np.ndarray, count: int, yaw_deg: float) -> np.ndarray | None:
    """The tip markers' sub-pixel centres (count, 2), ordered along the contact line at about
    ``yaw_deg``; None unless exactly ``count`` markers are seen in a line."""
    bgr = image.astype(np.float32)
    score = bgr[..., 0] - np.maximum(bgr[..., 1], bgr[..., 2])  # blue over the rest
    found = [c for c, _ in _blobs(score, 45.0, 2, 120)]
    if len(found) != count:
        return None
    pts = np.array(found)
    d = np.array([math.cos(math.radians(yaw_deg)), math.sin(math.radians(yaw_deg))])
    pts = pts[np.argsort(pts @ d)]
    span = np.linalg.norm(pts[-1] - pts[0])
    u = (pts[-1] - pts[0]) / max(span, 1e-9)
    off_line = np.abs((pts[:, 0] - pts[0, 0]) * u[1] - (pts[:, 1] - pts[0, 1]) * u[0])
    return pts if span > 0 and off_line.max() < 3.0 else None


def find_dots(image: np.ndarray, expected_px: np.ndarray, radius_px: float = 15.0
              ) -> np.ndarray:
    """Dark dots' sub-pixel centres near each expected pixel (n, 2); NaN where none is."""
    import cv2

    grey = image.astype(np.float32).mean(-1) if image.ndim == 3 else image.astype(np.float32)
    background = cv2.dilate(grey, np.ones((15, 15), np.uint8))  # the paper around each dot
    score = background - grey
    found = _blobs(score, 80.0, 20, 400)
    out = np.full((len(expected_px), 2), np.nan)
    if not found:
        return out
    centres = np.array([c for c, _ in found])
    for i, e in enumerate(np.asarray(expected_px, float)):
        d = np.linalg.norm(centres - e, axis=1)
        j = int(np.argmin(d))
        if d[j] <= radius_px:
            out[i] = centres[j]
    return out


# --- the model --------------------------------------------------------------------------------


def _rotation(rvec: np.ndarray) -> np.ndarray:
    import cv2

    return cv2.Rodrigues(np.asarray(rvec, float).reshape(3, 1))[0]


def project(K: np.ndarray, R: np.ndarray, t: np.ndarray, xy: np.ndarray, z: float
            ) -> np.ndarray:
    """Robot-frame points (n, 2) at height ``z`` -> undistorted pixels (n, 2); the camera
    sees world (X, Y, -Z)."""
    world = np.column_stack([xy[:, 0], xy[:, 1], np.full(len(xy), -z)])
    cam = world @ R.T + t
    return np.column_stack([K[0, 0] * cam[:, 0] / cam[:, 2] + K[0, 2],
                            K[1, 1] * cam[:, 1] / cam[:, 2] + K[1, 2]])


def plane_homography(K: np.ndarray, R: np.ndarray, t: np.ndarray, z: float) -> np.ndarray:
    """Undistorted px -> robot mm on the plane at height ``z``."""
    H = K @ np.column_stack([R[:, 0], R[:, 1], t - z * R[:, 2]])
    inv = np.linalg.inv(H)
    return inv / inv[2, 2]


def tip_positions(arm: ArmModel, commands: np.ndarray, lags: np.ndarray, probe_mm: float,
                  tips: int) -> np.ndarray:
    """(n, tips, 2) where the tips are for machine commands and lag flags (n, 2)."""
    poses = arm.contacts(commands, lags * arm.backlash)
    t = np.radians(poses[:, 2])
    d = np.column_stack([np.cos(t), np.sin(t)])
    s = (np.linspace(0.0, 1.0, tips) - 0.5) * probe_mm
    return poses[:, None, :2] + s[None, :, None] * d[:, None, :]


def _plate_on_bed(p: np.ndarray, pts: np.ndarray) -> np.ndarray:
    c, s = math.cos(p[2]), math.sin(p[2])
    return pts @ np.array([[c, s], [-s, c]]) + p[:2]


@dataclass
class Fit:
    """A solved fit: parameters, their 1-sigma, the residual RMS (px) and the camera."""

    arm: ArmModel
    sd: dict[str, float]
    rms_px: float
    R: np.ndarray
    t: np.ndarray
    plate: np.ndarray  # dx, dy mm and rotation (rad) of the plate on the bed
    K: np.ndarray


def solve(sightings: list[Sighting], intrinsics: Intrinsics, plate: DotPlate, r0: float,
          probe_mm: float, tip_z: float) -> Fit:
    """The joint least-squares fit (see the module); CalibrationFailed if it cannot."""
    import cv2
    from scipy.optimize import least_squares

    K = intrinsics.K
    used = [s for s in sightings if s.tips_px is not None]
    cmds = np.array([s.command for s in used], float)
    lags = np.array([s.lag for s in used], float)
    tips_obs = np.array([intrinsics.undistort(s.tips_px) for s in used])
    ntips = tips_obs.shape[1]
    plate_pts = plate.points()
    dots = []  # (which plate dots, their undistorted pixels) per frame that saw any
    for s in sightings:
        ok = np.isfinite(s.dots_px).all(1)
        if ok.any():
            dots.append((np.nonzero(ok)[0], intrinsics.undistort(s.dots_px[ok])))
    if not dots:
        raise CalibrationFailed("the fiducial plate was not seen: no dots found in any frame")
    i0, d0 = max(dots, key=lambda d: len(d[0]))
    if len(i0) < 6:
        raise CalibrationFailed(f"only {len(i0)} fiducial plate dots found: the plate is not "
                                "in view")
    obj = np.column_stack([plate_pts[i0], np.full(len(i0), -plate.z_mm)])
    ok, rvec, tvec = cv2.solvePnP(obj, d0, K, None, flags=cv2.SOLVEPNP_ITERATIVE)
    if not ok:
        raise CalibrationFailed("the fiducial plate's dots give no camera pose")
    x0 = np.r_[rvec.ravel(), tvec.ravel(), 0.0, 0.0, 0.0, np.zeros(len(_KIN))]

    def unpack(x: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, ArmModel]:
        arm = ArmModel(r0, **dict(zip(_KIN, x[9:], strict=True)))
        return _rotation(x[:3]), x[3:6], x[6:9], arm

    def residuals(x: np.ndarray) -> np.ndarray:
        R, t, p, arm = unpack(x)
        parts = [(project(K, R, t, _plate_on_bed(p, plate_pts[i]), plate.z_mm) - d).ravel()
                 for i, d in dots]
        tips = tip_positions(arm, cmds, lags, probe_mm, ntips).reshape(-1, 2)
        parts.append((project(K, R, t, tips, tip_z) - tips_obs.reshape(-1, 2)).ravel())
        return np.concatenate(parts)

    try:
        sol = least_squares(residuals, x0, x_scale="jac", max_nfev=200)
    except (ValueError, np.linalg.LinAlgError) as exc:
        raise CalibrationFailed(f"the calibration fit failed: {exc}") from None
    m, n = sol.fun.size, sol.x.size
    rms = float(np.sqrt(np.mean(sol.fun**2)))
    R, t, p, arm = unpack(sol.x)
    problem = ""
    if not sol.success or not np.isfinite(sol.x).all():
        problem = "the fit did not converge"
    elif rms > MAX_RMS_PX:
        problem = f"the sightings disagree with the model by {rms:.2f} px RMS (over " \
                  f"{MAX_RMS_PX} px): a tip or dot was misread, or the camera moved"
    else:
        bad = [k for k in _KIN if abs(getattr(arm, k)) > KIN_LIMITS[k]]
        if bad:
            problem = f"the fit put {bad[0]} at {getattr(arm, bad[0]):.3g}, beyond any bench"
    if problem:
        raise CalibrationFailed(f"calibration failed: {problem}; nothing was written")
    J = sol.jac
    s2 = 2 * sol.cost / max(m - n, 1)
    try:
        cov = np.linalg.inv(J.T @ J) * s2
    except np.linalg.LinAlgError:
        raise CalibrationFailed("calibration failed: the sightings do not pin every parameter "
                         "(spread them over the field, yaws and approach sides)") from None
    sd = {k: float(math.sqrt(max(cov[9 + i, 9 + i], 0.0))) for i, k in enumerate(_KIN)}
    return Fit(arm, sd, rms, R, t, p, K)


def check_sightings(sightings: list[Sighting]) -> None:
    """Refuse a set of sightings that cannot pin the model, naming what is missing."""
    seen = [s for s in sightings if s.tips_px is not None]
    missing = len(sightings) - len(seen)
    if len(seen) < MIN_SIGHTINGS:
        why = f" (the tips were not visible in {missing} of {len(sightings)} frames)" \
            if missing else ""
        raise CalibrationFailed(f"{len(seen)} tip sightings are too few: the fit needs at least "
                         f"{MIN_SIGHTINGS}{why}")
    yaws = {round(s.command[2], 1) for s in seen}
    if len(yaws) < 3:
        raise CalibrationFailed(f"the tips were sighted at {len(yaws)} yaw(s): arm length, yaw "
                                "zero and contact-line offset need at least 3")
    for axis, name in ((0, "X"), (1, "Y")):
        sides = {s.lag[axis] for s in seen}
        if len(sides) < 2:
            raise CalibrationFailed(f"every sighting approached {name} from the same side: "
                                    "backlash needs both")


def held_out(sightings: list[Sighting], fit_args: tuple, intrinsics: Intrinsics,
             probe_mm: float, tip_z: float) -> np.ndarray:
    """Tip errors (k, 2) mm of every ``HOLD_OUT``-th sighting, predicted by a fit without it."""
    seen = [s for s in sightings if s.tips_px is not None]
    test = seen[HOLD_OUT - 1::HOLD_OUT]
    train = [s for s in seen if all(s is not t for t in test)]
    if not test or len(train) < MIN_SIGHTINGS:
        return np.zeros((0, 2))
    fit = solve(train, intrinsics, *fit_args)
    H = plane_homography(fit.K, fit.R, fit.t, tip_z)
    from labflow_vision.calibration import apply_homography

    errors = []
    for s in test:
        seen_mm = apply_homography(H, intrinsics.undistort(s.tips_px))
        model = tip_positions(fit.arm, np.array([s.command]), np.array([s.lag], float),
                              probe_mm, len(seen_mm))[0]
        errors.append(seen_mm - model)
    return np.concatenate(errors)


def calibration_from(fit: Fit, intrinsics: Intrinsics, plane_z: float,
                     sightings: list[Sighting], plate: DotPlate, errors: np.ndarray,
                     probe_mm: float, tip_z: float) -> Calibration:
    """The ``rectify`` stage's calibration (the slide plane at ``plane_z``) with the arm."""
    H = plane_homography(fit.K, fit.R, fit.t, plane_z)
    best = max(sightings, key=lambda s: int(np.isfinite(s.dots_px).all(1).sum()))
    ok = np.isfinite(best.dots_px).all(1)
    pairs_mm = _plate_on_bed(fit.plate, plate.points()[ok])
    seen = sum(s.tips_px is not None for s in sightings)
    report = {
        "method": "auto",
        "sightings": seen,
        "frames": len(sightings),
        "fit_rms_px": round(fit.rms_px, 4),
        "held_out_tips": len(errors),
        "held_out_rms_mm": round(float(np.sqrt(np.mean(np.sum(errors**2, 1)))), 5)
        if len(errors) else None,
        "held_out_max_mm": round(float(np.linalg.norm(errors, axis=1).max()), 5)
        if len(errors) else None,
        "plate_z_mm": plate.z_mm,
        "plane_z_mm": plane_z,
        "probe_mm": probe_mm,
        "plane_model": "pose",
        "mesh": False,
        "camera_pose": {"R": fit.R.tolist(), "t_mm": fit.t.tolist(), "tip_z_mm": tip_z},
    }
    kin = {**fit.arm.as_dict(), "sd": {k: round(v, 6) for k, v in fit.sd.items()},
           "units": {k: u for k, (u, _) in ARM_FIELDS.items()}}
    return Calibration(tuple(intrinsics.size), H, intrinsics, None, best.dots_px[ok], pairs_mm,
                       report, kinematics=kin)


# --- the procedure ----------------------------------------------------------------------------


def targets(field_mm: tuple[float, float, float, float], count: int
            ) -> list[tuple[Pose, int, int]]:
    """``count`` contact poses spread over the field (a 2-D Halton set, inset by the probe's
    reach), yaws cycling over the envelope, approach sides cycling over the four quadrants."""
    x0, y0, x1, y1 = field_mm
    inset_x, inset_y = 14.0, 8.0
    yaws = (0.0, 40.0, 14.0, 27.0)
    sides = ((1, 1), (0, 0), (1, 0), (0, 1))

    def halton(i: int, base: int) -> float:
        f, r = 1.0, 0.0
        while i:
            f /= base
            r += f * (i % base)
            i //= base
        return r

    out = []
    for k in range(count):
        x = x0 + inset_x + halton(k + 1, 2) * (x1 - x0 - 2 * inset_x)
        y = y0 + inset_y + halton(k + 1, 3) * (y1 - y0 - 2 * inset_y)
        sx, sy = sides[(k + k // len(yaws)) % len(sides)]  # every side meets every yaw
        out.append((Pose(x, y, yaws[k % len(yaws)]), sx, sy))
    return out


async def sight(camera: Any, motion: Any, poses: list[tuple[Pose, int, int]],
                guess: Calibration, plate: DotPlate, tips: int) -> list[Sighting]:
    """Move to each pose (its last move from the chosen side per axis) with the nominal arm
    and no backlash compensation, and sight the tips and the plate's dots."""
    from labflow_vision.imageio import as_bgr8

    arm = PivotArm(motion.params.r0_mm)
    tip_z = motion.params.travel_z_mm
    expected_dots = guess.to_px(plate.points())
    saved = motion.kinematics
    motion.set_kinematics(None)  # the machine as it is: the fit is what finds its errors
    seen: dict[int, Sighting] = {}
    try:
        if not motion.homed:
            await motion.home()
        for k in await _visiting_order(motion, arm, [p for p, _, _ in poses]):
            pose, lag_x, lag_y = poses[k]
            # lag 1: the last move on the axis goes towards -, so it starts on the + side
            pre = Pose(pose.x + (APPROACH_MM if lag_x else -APPROACH_MM),
                       pose.y + (APPROACH_MM if lag_y else -APPROACH_MM), pose.theta_deg)
            await motion.move_to(pre)
            await motion.move_z(tip_z)  # homing may leave Z high: the tips must be in focus
            await motion.move_to(pose)
            frame = as_bgr8(await camera.capture(), "bed camera frame")
            cmd = arm.command_for(pose)
            seen[k] = Sighting((cmd.x, cmd.y, cmd.theta_deg), (lag_x, lag_y),
                               find_tips(frame, tips, pose.theta_deg),
                               find_dots(frame, expected_dots))
    finally:
        motion.set_kinematics(saved)
    return [seen[k] for k in range(len(poses))]  # in the order asked (the hold-outs by it)


async def _visiting_order(motion: Any, arm: PivotArm, poses: list[Pose]) -> list[int]:
    """The poses' indices in an order quick to travel from where the head is, where the
    positioner has a motion model (else as given): a Halton set jumps across the field and
    the yaws."""
    model = getattr(motion, "motion_model", None)
    if model is None or not hasattr(motion, "position"):
        return list(range(len(poses)))
    here = arm.command_for(await motion.position())
    commands = np.array([here.as_list()] + [arm.command_for(p).as_list() for p in poses])
    return [k - 1 for k in travel_order(model.time_matrix(commands))[1:]]


def travel_order(times: np.ndarray) -> list[int]:
    """An open path through every node from node 0, short in pairwise ``times`` (n, n): the
    ``nearest`` planner's greedy path, then 2-opt reversals while they shorten it (both
    deterministic, so a run's sightings are visited alike every time)."""
    from labflow.plugins import get_registry, instantiate

    nearest = instantiate(get_registry().get("planner", "nearest"), {})
    n = len(times)
    order = [0, *(k + 1 for k in nearest.plan(times))]
    better = True
    while better:
        better = False
        for i in range(1, n - 1):
            for j in range(i + 1, n):
                a, b = order[i - 1], order[i]
                c, d = order[j], order[j + 1] if j + 1 < n else None
                old = times[a, b] + (times[c, d] if d is not None else 0.0)
                new = times[a, c] + (times[b, d] if d is not None else 0.0)
                if new < old - 1e-9:
                    order[i:j + 1] = order[i:j + 1][::-1]
                    better = True
    return order


def fit_calibration(sightings: list[Sighting], intrinsics: Intrinsics, plate: DotPlate,
                    r0: float, probe_mm: float, tip_z: float, plane_z: float) -> Calibration:
    """Check, fit, hold out, and make the calibration (with its arm model)."""
    check_sightings(sightings)
    args = (plate, r0, probe_mm, tip_z)
    fit = solve(sightings, intrinsics, *args)
    errors = held_out(sightings, args, intrinsics, probe_mm, tip_z)
    return calibration_from(fit, intrinsics, plane_z, sightings, plate, errors, probe_mm, tip_z)


RECHECK_SIGHTINGS = 3
RECHECK_FACTOR = 1.5  # a cached calibration is kept while fresh sightings agree with it
# within this many times its own held-out RMS (the tips' noise alone gives about that)


def recheck_limit(cal: Calibration) -> float:
    """mm: how far fresh sightings may be from ``cal`` for it to be kept."""
    return RECHECK_FACTOR * float(cal.report.get("held_out_rms_mm") or 0.04)


def disagreement(cal: Calibration, sightings: list[Sighting], probe_mm: float) -> float | None:
    """RMS (mm) between fresh tip sightings and where ``cal`` (an ``--auto`` file) puts the
    tips; None if it cannot tell (no camera pose or arm model, or no tips seen)."""
    from labflow_vision.calibration import apply_homography

    pose = cal.report.get("camera_pose")
    seen = [s for s in sightings if s.tips_px is not None]
    if not pose or not cal.kinematics or cal.intrinsics is None or not seen:
        return None
    arm = ArmModel.from_dict(cal.kinematics)
    H = plane_homography(cal.intrinsics.K, np.array(pose["R"]), np.array(pose["t_mm"]),
                         float(pose["tip_z_mm"]))
    errors = []
    for s in seen:
        assert s.tips_px is not None
        model = tip_positions(arm, np.array([s.command]), np.array([s.lag], float), probe_mm,
                              len(s.tips_px))[0]
        errors.append(apply_homography(H, cal.intrinsics.undistort(s.tips_px)) - model)
    return float(np.sqrt(np.mean(np.sum(np.concatenate(errors) ** 2, axis=1))))


async def still_valid(camera: Any, motion: Any, cal: Calibration, settings: AutoSettings
                      ) -> float | None:
    """Sight the tips ``RECHECK_SIGHTINGS`` times; the disagreement with ``cal`` (mm)."""
    poses = targets(settings.guess.field_mm(), RECHECK_SIGHTINGS)
    found = await sight(camera, motion, poses, settings.guess, settings.plate, settings.tips)
    return disagreement(cal, found, settings.probe_mm)


# --- on a recipe's devices ------------------------------------------------------------------


@dataclass(frozen=True)
class AutoSettings:
    """What ``labflow calibrate --auto`` needs besides the devices."""

    intrinsics: Intrinsics
    guess: Calibration  # an earlier calibration: only to know where the plate's dots are
    sightings: int = 24
    probe_mm: float = 4.5
    tips: int = 4
    plate: DotPlate = DotPlate()


async def calibrate_devices(camera: Any, motion: Any, settings: AutoSettings) -> Calibration:
    """Sight and fit on open devices: a bed camera and a Marlin-like motion device."""
    poses = targets(settings.guess.field_mm(), settings.sightings)
    found = await sight(camera, motion, poses, settings.guess, settings.plate, settings.tips)
    p = motion.params
    plane_z = p.surface_z_mm if p.surface_z_mm is not None else settings.plate.z_mm
    return fit_calibration(found, settings.intrinsics, settings.plate, p.r0_mm,
                           settings.probe_mm, p.travel_z_mm, plane_z)


def recipe_roles(loaded: Any, camera: str | None, motion: str | None) -> tuple[str, str]:
    """The recipe's bed camera and motion devices: as named, else ``bed_camera`` and the
    effector's motion device (or ``motion``)."""
    devices = loaded.recipe.devices
    eff = loaded.recipe.effector
    motion = motion or (eff.devices.get("motion") if eff else None) or "motion"
    camera = camera or "bed_camera"
    for name, what, flag in ((camera, "a camera over the probe bed", "--camera"),
                             (motion, "the motion device", "--motion")):
        if name not in devices:
            raise UsageError(f"{loaded.source}: no device '{name}' ({what}): name it with {flag}")
    return camera, motion


async def calibrate_recipe(loaded: Any, camera: str, motion: str, settings: AutoSettings
                           ) -> Calibration:
    """Open the recipe's devices (in order, addresses resolved as a run does), calibrate,
    and close them again."""
    from contextlib import AsyncExitStack

    from labflow.plugins import get_registry, instantiate
    from labflow.recipe import resolve_addresses

    registry = get_registry()
    opened: dict[str, Any] = {}
    async with AsyncExitStack() as stack:
        for name, spec in loaded.recipe.devices.items():
            device = instantiate(registry.get("device", spec.plugin),
                                 resolve_addresses(spec.params, opened))
            if hasattr(device, "open"):
                await device.open()
            if hasattr(device, "close"):
                stack.push_async_callback(_closed, device)
            opened[name] = device
        try:
            return await calibrate_devices(opened[camera], opened[motion], settings)
        finally:
            await opened[motion].lift()


async def _closed(device: Any) -> None:
    result = device.close()
    if hasattr(result, "__await__"):
        await result


def report_rows(cal: Calibration) -> list[tuple[str, Any]]:
    """The table ``calibrate --auto`` prints: each estimate +- its 1-sigma, then the checks."""
    k, r = cal.kinematics or {}, cal.report
    rows: list[tuple[str, Any]] = []
    for name, (unit, meaning) in ARM_FIELDS.items():
        rows.append((f"{name} ({meaning})", f"{k[name]:+.4f} ± {k['sd'][name]:.4f} {unit}"))
    rows += [
        ("tip sightings (frames)", f"{r['sightings']} ({r['frames']})"),
        ("fit RMS, px", r["fit_rms_px"]),
        (f"held-out tips ({r['held_out_tips']}), RMS mm", r["held_out_rms_mm"]),
        ("held-out tips, max mm", r["held_out_max_mm"]),
        ("scale at centre, mm/px", round(cal.mm_per_px(), 6)),
    ]
    return rows
