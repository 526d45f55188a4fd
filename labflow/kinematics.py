"""Motion timing and head geometry shared by simulators, drivers and planners.

One trapezoidal model serves all three, so a planner's cost in seconds, a driver's command
timeout and a simulator's modelled move time agree by construction.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from labflow.geometry import Pose


@dataclass(frozen=True)
class AxisLimits:
    """Top speed and acceleration of one axis (units/s and units/s^2)."""

    speed: float
    accel: float

    def __post_init__(self) -> None:
        if not (self.speed > 0 and self.accel > 0):
            raise ValueError("axis speed and acceleration must be positive")


def trapezoid_time(distance: np.ndarray | float, axis: AxisLimits) -> np.ndarray | float:
    """Time to travel ``distance`` from rest to rest: accelerate, cruise, decelerate.

    Short moves never reach top speed and follow a triangle: t = 2 sqrt(d / a).
    """
    d = np.abs(np.asarray(distance, float))
    v, a = axis.speed, axis.accel
    d_ramp = v * v / a  # distance spent accelerating plus decelerating
    t = np.where(d >= d_ramp, d / v + v / a, 2.0 * np.sqrt(d / a))
    return float(t) if t.ndim == 0 else t


def trapezoid_position(t: float, distance: float, axis: AxisLimits) -> float:
    """Distance covered after ``t`` seconds of a rest-to-rest move of ``distance`` (>= 0)."""
    v, a = axis.speed, axis.accel
    total = float(trapezoid_time(distance, axis))
    if t <= 0:
        return 0.0
    if t >= total:
        return distance
    peak = min(v, math.sqrt(distance * a))  # cruise speed actually reached
    t_ramp = peak / a
    if t < t_ramp:
        return 0.5 * a * t * t
    ramp_d = 0.5 * a * t_ramp * t_ramp
    if t < total - t_ramp:
        return ramp_d + peak * (t - t_ramp)
    left = total - t
    return distance - 0.5 * a * left * left


@dataclass(frozen=True)
class MotionModel:
    """A gantry whose XY (a straight-line path), Z and yaw axes move together.

    A combined move ends when its slowest axis does: XY along the path at ``xy`` limits, yaw
    at ``yaw`` limits. Defaults are the project's Marlin defaults (docs/simulator.md).
    """

    xy: AxisLimits = AxisLimits(100.0, 500.0)
    z: AxisLimits = AxisLimits(10.0, 100.0)
    yaw: AxisLimits = AxisLimits(90.0, 360.0)

    def move_time(self, a: Pose, b: Pose) -> float:
        """Seconds for one XY+yaw move between two poses."""
        dxy = math.hypot(b.x - a.x, b.y - a.y)
        dyaw = abs(b.theta_deg - a.theta_deg)
        return max(float(trapezoid_time(dxy, self.xy)), float(trapezoid_time(dyaw, self.yaw)))

    def z_time(self, dz: float) -> float:
        return float(trapezoid_time(dz, self.z))

    def time_matrix(self, poses: np.ndarray) -> np.ndarray:
        """Pairwise move times between poses given as an (n, 3) array of x, y, yaw."""
        p = np.asarray(poses, float)
        dxy = np.hypot(p[:, None, 0] - p[None, :, 0], p[:, None, 1] - p[None, :, 1])
        dyaw = np.abs(p[:, None, 2] - p[None, :, 2])
        return np.maximum(trapezoid_time(dxy, self.xy), trapezoid_time(dyaw, self.yaw))


@dataclass(frozen=True)
class PivotArm:
    """A contact point on an arm of length ``r0`` from the yaw pivot.

    Frame: commanded XY equals the contact point at yaw 0, where the arm points along -Y
    from the pivot. Yaw turns the arm from +X toward +Y, so for a contact (x0, y0, theta0) the
    command is (paper supplement):

        x_t = x0 - r0 cos(90 - theta0)
        y_t = y0 - r0 + r0 sin(90 - theta0)
    """

    r0: float

    def command_for(self, contact: Pose) -> Pose:
        """The XY/yaw command that puts the contact point at ``contact``."""
        t = math.radians(90.0 - contact.theta_deg)
        return Pose(
            contact.x - self.r0 * math.cos(t),
            contact.y - self.r0 + self.r0 * math.sin(t),
            contact.theta_deg,
        )

    def contact_for(self, command: Pose) -> Pose:
        """Where the contact point lands for an XY/yaw command."""
        t = math.radians(command.theta_deg)
        return Pose(
            command.x + self.r0 * math.sin(t),
            command.y + self.r0 - self.r0 * math.cos(t),
            command.theta_deg,
        )

    def commands(self, poses: np.ndarray) -> np.ndarray:
        """Vectorised :meth:`command_for` over an (n, 3) array of contacts."""
        p = np.asarray(poses, float)
        t = np.radians(p[:, 2])
        return np.column_stack(
            [p[:, 0] - self.r0 * np.sin(t), p[:, 1] - self.r0 + self.r0 * np.cos(t), p[:, 2]]
        )


# The fitted arm model's fields: name -> (unit, meaning); ``ArmModel.as_dict`` writes these.
ARM_FIELDS: dict[str, tuple[str, str]] = {
    "x_scale_pct": ("%", "true X travel per commanded mm, minus 1"),
    "y_scale_pct": ("%", "true Y travel per commanded mm, minus 1"),
    "xy_skew_deg": ("deg", "the Y axis tilted towards +X"),
    "backlash_x_mm": ("mm", "X lost motion after a move towards -"),
    "backlash_y_mm": ("mm", "Y lost motion after a move towards -"),
    "arm_length_error_mm": ("mm", "true arm length minus the nominal r0"),
    "yaw_zero_deg": ("deg", "true yaw minus the commanded yaw"),
    "contact_line_offset_mm": ("mm", "contact line midpoint sideways of the arm's end"),
}


@dataclass(frozen=True)
class ArmModel:
    """A gantry and yaw arm as they really are: the :class:`PivotArm` with its errors.

    The carriage moves ``A (command + lag)``: X and Y scaled, the Y axis tilted by the skew,
    and ``lag`` the backlash an axis trails its command by after a move towards -. The
    pivot sits ``r0`` (nominal, +Y) from the carriage; the arm is ``r0 + arm_length_error``
    long at the commanded yaw plus ``yaw_zero``, and the contact line's midpoint sits
    ``contact_line_offset`` along the line from the arm's end. All zero: the ``PivotArm``.
    """

    r0: float
    x_scale_pct: float = 0.0
    y_scale_pct: float = 0.0
    xy_skew_deg: float = 0.0
    backlash_x_mm: float = 0.0
    backlash_y_mm: float = 0.0
    arm_length_error_mm: float = 0.0
    yaw_zero_deg: float = 0.0
    contact_line_offset_mm: float = 0.0

    @property
    def axes(self) -> np.ndarray:
        """The carriage's 2x2 map from commanded to true X, Y."""
        a = math.radians(self.xy_skew_deg)
        sx, sy = 1 + self.x_scale_pct / 100, 1 + self.y_scale_pct / 100
        return np.array([[sx, math.sin(a) * sy], [0.0, math.cos(a) * sy]])

    @property
    def backlash(self) -> np.ndarray:
        return np.array([self.backlash_x_mm, self.backlash_y_mm])

    def contacts(self, commands: np.ndarray, lag: np.ndarray | None = None) -> np.ndarray:
        """True contact poses (n, 3) for machine commands (n, 3: X, Y, yaw) and lags (n, 2)."""
        c = np.atleast_2d(np.asarray(commands, float))
        lag = np.zeros((len(c), 2)) if lag is None else np.atleast_2d(lag)
        carriage = (c[:, :2] + lag) @ self.axes.T
        t = np.radians(c[:, 2] + self.yaw_zero_deg)
        r, off = self.r0 + self.arm_length_error_mm, self.contact_line_offset_mm
        return np.column_stack([
            carriage[:, 0] + r * np.sin(t) + off * np.cos(t),
            carriage[:, 1] + self.r0 - r * np.cos(t) + off * np.sin(t),
            c[:, 2] + self.yaw_zero_deg,
        ])

    def contact_for(self, command: Pose, lag: tuple[float, float] = (0.0, 0.0)) -> Pose:
        """The contact pose an XY/yaw command makes, the axes trailing by ``lag``."""
        return Pose(*self.contacts(np.array([command.as_list()]), np.array([lag]))[0])

    def command_for(self, contact: Pose) -> Pose:
        """The XY/yaw command (before backlash) whose carriage puts the contact at ``contact``."""
        t = math.radians(contact.theta_deg)
        r, off = self.r0 + self.arm_length_error_mm, self.contact_line_offset_mm
        carriage = np.array([contact.x - r * math.sin(t) - off * math.cos(t),
                             contact.y - self.r0 + r * math.cos(t) - off * math.sin(t)])
        x, y = np.linalg.solve(self.axes, carriage)
        return Pose(float(x), float(y), contact.theta_deg - self.yaw_zero_deg)

    def approach(self, target: float, current: float, axis: int) -> tuple[float, float]:
        """The command on one axis that ends at ``target`` despite backlash, from ``current``,
        and the lag it leaves: ahead of us it is reached moving +, with no lag; otherwise by
        moving - to ``target - backlash``, so the carriage trails to the target."""
        b = float(self.backlash[axis])
        if target > current + 1e-3 or b <= 0:
            return target, 0.0
        return target - b, b

    def as_dict(self) -> dict[str, float]:
        return {"r0_mm": self.r0, **{name: float(getattr(self, name)) for name in ARM_FIELDS}}

    @classmethod
    def from_dict(cls, doc: dict) -> ArmModel:
        """From :meth:`as_dict`'s form; a missing error is 0, an unknown name a ValueError."""
        unknown = set(doc) - set(ARM_FIELDS) - {"r0_mm", "sd", "units"}
        if unknown:
            raise ValueError(f"unknown kinematics field(s): {', '.join(sorted(unknown))}")
        values = {name: float(doc.get(name, 0.0)) for name in ARM_FIELDS}
        if not all(math.isfinite(v) for v in values.values()):
            raise ValueError("kinematics values must be finite numbers")
        return cls(float(doc["r0_mm"]), **values)
