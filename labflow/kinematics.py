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
