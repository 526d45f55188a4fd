"""A real bench's errors: the ``bench`` section of the simulator config, drawn per lab seed.

``bench: realistic`` (the default) draws every error of the table below uniformly from its
range with the lab's seed; ``bench: ideal`` is an exact bench (every error 0). Either preset
takes per-field overrides, which fix that error whatever the preset::

    bench: realistic
    bench: {preset: ideal, arm_length_error_mm: 0.4}

Each error acts through the physics where a real one does: the gantry (:class:`Mechanics`:
axis scale, non-orthogonality, backlash, the yaw head's arm, zero and contact line, the Z
drift of the probe height), the slide exchange (:meth:`BenchErrors.exchange_pose`), the
contacts (:class:`Contact`), the LEDs (``leds.LedBoard``) and the calibration fixtures'
marks (``fixtures.point_pairs``). ``bench.json`` in the truth records what was drawn.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import Any, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, model_validator

from labflow.geometry import Pose

# name (unit in it): (low, high, the realistic value or None to draw it uniformly in
# [low, high], meaning). [low, high] also bounds an override (a backlash's from 0).
TABLE: dict[str, tuple[float, float, float | None, str]] = {
    "x_scale_pct": (-0.3, 0.3, None, "X steps/mm scale error"),
    "y_scale_pct": (-0.3, 0.3, None, "Y steps/mm scale error"),
    "xy_nonorthogonality_deg": (-0.15, 0.15, None, "Y axis tilt towards +X"),
    "backlash_x_mm": (0.02, 0.08, None, "X lost motion on reversal"),
    "backlash_y_mm": (0.02, 0.08, None, "Y lost motion on reversal"),
    "arm_length_error_mm": (-0.4, 0.4, None, "true yaw arm length minus the nominal r0"),
    "yaw_zero_offset_deg": (-1.0, 1.0, None, "true yaw minus the commanded yaw"),
    "contact_line_offset_mm": (-0.2, 0.2, None, "contact line midpoint sideways of the arm"),
    "z_drift_um_per_h": (-40.0, 40.0, None, "probe height drift (10-40, sign random)"),
    "exchange_shift_mm": (0.0, 0.4, 0.4, "slide shift per exchange, each axis up to"),
    "exchange_rotation_deg": (0.0, 1.0, 1.0, "slide rotation per exchange up to"),
    "mark_noise_px": (0.0, 2.0, 0.3, "calibration mark detection noise, RMS per axis"),
    "contact_median_ohm": (0.0, 1e6, 2000.0, "median contact resistance (log-normal)"),
    "poor_contact_rate": (0.0, 0.5, 0.03, "share of touchdowns that make a poor contact"),
    "led_loss_pct_per_h": (0.0, 10.0, 0.5, "LED intensity loss per hour lit"),
}
_DRIFT_MIN = 10.0  # |z drift| drawn in 10-40 um/h

CONTACT_SIGMA = 0.5  # log-normal shape of the contact resistance
POOR_FACTOR = 1e7  # a poor contact's resistance over a good one's
POOR_NOISE = 0.2  # relative scatter of each reading through a poor contact
POOR_FIX_MM = 0.05  # pressing this much further ...
POOR_FIX_P = 0.8  # ... fixes this share of poor contacts; re-seating draws a new contact
FOUR_POINT_SERIES = 0.01  # share of the contact resistance a four-point reading sees


def _override(name: str) -> Any:
    """An override's field: bounded by the table's range (a backlash may be overridden to 0)."""
    lo, hi, _, meaning = TABLE[name]
    return Field(None, ge=0.0 if name.startswith("backlash") else lo, le=hi,
                 description=meaning)


class BenchConfig(BaseModel):
    """The ``bench`` section: a preset and per-error overrides (None: the preset's value)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    preset: Literal["realistic", "ideal"] = "realistic"
    x_scale_pct: float | None = _override("x_scale_pct")
    y_scale_pct: float | None = _override("y_scale_pct")
    xy_nonorthogonality_deg: float | None = _override("xy_nonorthogonality_deg")
    backlash_x_mm: float | None = _override("backlash_x_mm")
    backlash_y_mm: float | None = _override("backlash_y_mm")
    arm_length_error_mm: float | None = _override("arm_length_error_mm")
    yaw_zero_offset_deg: float | None = _override("yaw_zero_offset_deg")
    contact_line_offset_mm: float | None = _override("contact_line_offset_mm")
    z_drift_um_per_h: float | None = _override("z_drift_um_per_h")
    exchange_shift_mm: float | None = _override("exchange_shift_mm")
    exchange_rotation_deg: float | None = _override("exchange_rotation_deg")
    mark_noise_px: float | None = _override("mark_noise_px")
    contact_median_ohm: float | None = _override("contact_median_ohm")
    poor_contact_rate: float | None = _override("poor_contact_rate")
    led_loss_pct_per_h: float | None = _override("led_loss_pct_per_h")

    @model_validator(mode="before")
    @classmethod
    def _preset_name(cls, data: object) -> object:
        return {"preset": data} if isinstance(data, str) else data

    @classmethod
    def __get_pydantic_json_schema__(cls, core_schema: Any, handler: Any) -> dict:
        # ``bench: ideal`` is the preset's name alone.
        return {"anyOf": [{"enum": ["realistic", "ideal"]}, handler(core_schema)]}

    def draw(self, seed: int, events_seed: int | None = None) -> BenchErrors:
        """The bench of lab ``seed``: overrides as given, the rest from the preset; its
        random events (exchanges, contacts, marks) from ``events_seed``, else ``seed``."""
        rng = np.random.default_rng([seed, 0xBE7C])
        values = {}
        for name, (lo, hi, fixed, _) in TABLE.items():
            drawn = fixed if fixed is not None else float(rng.uniform(lo, hi))
            if name == "z_drift_um_per_h":  # 10-40 um/h, either sign
                drawn = math.copysign(float(rng.uniform(_DRIFT_MIN, hi)), drawn)
            given = getattr(self, name)
            values[name] = given if given is not None else (
                drawn if self.preset == "realistic" else 0.0)
        return BenchErrors(**values, seed=seed if events_seed is None else events_seed)


assert set(TABLE) == set(BenchConfig.model_fields) - {"preset"}


@dataclass(frozen=True)
class BenchErrors:
    """One bench's errors, in the units their names say."""

    x_scale_pct: float
    y_scale_pct: float
    xy_nonorthogonality_deg: float
    backlash_x_mm: float
    backlash_y_mm: float
    arm_length_error_mm: float
    yaw_zero_offset_deg: float
    contact_line_offset_mm: float
    z_drift_um_per_h: float
    exchange_shift_mm: float
    exchange_rotation_deg: float
    mark_noise_px: float
    contact_median_ohm: float
    poor_contact_rate: float
    led_loss_pct_per_h: float
    seed: int = 0  # the random stream of its events: exchanges, contacts, the marks

    def summary(self) -> dict:
        """``bench.json``'s errors, named as in the table (units in the names)."""
        doc = asdict(self)
        doc.pop("seed")
        return doc

    def exchange_pose(self, count: int) -> tuple[float, float, float]:
        """The ``count``-th exchange's (dx mm, dy mm, rotation deg): bed pose vs imaged pose."""
        rng = np.random.default_rng([self.seed, 0xE8C, count])
        s, r = self.exchange_shift_mm, self.exchange_rotation_deg
        return (float(rng.uniform(-s, s)), float(rng.uniform(-s, s)), float(rng.uniform(-r, r)))


IDEAL = BenchConfig.model_validate({"preset": "ideal"}).draw(0)


@dataclass(frozen=True)
class Exchange:
    """Where a slide lies on the bed relative to where it was imaged: a rotation of
    ``rotation_deg`` about ``center`` (the glass centre) and then a shift ``(dx, dy)``."""

    dx: float = 0.0
    dy: float = 0.0
    rotation_deg: float = 0.0
    center: tuple[float, float] = (0.0, 0.0)

    def to_slide(self, pose: Pose) -> Pose:
        """A pose in the robot frame, on the slide as it was imaged."""
        t = math.radians(self.rotation_deg)
        cx, cy = self.center
        u, v = pose.x - self.dx - cx, pose.y - self.dy - cy
        c, s = math.cos(t), math.sin(t)
        return Pose(cx + c * u + s * v, cy - s * u + c * v, pose.theta_deg - self.rotation_deg)

    def to_slide_xy(self, xy: np.ndarray) -> np.ndarray:
        """Bed points (..., 2) -> where they are on the slide as it was imaged."""
        t = math.radians(self.rotation_deg)
        c, s = math.cos(t), math.sin(t)
        p = np.asarray(xy, float) - np.array([self.dx, self.dy]) - self.center
        u, v = p[..., 0], p[..., 1]
        return np.stack([c * u + s * v, -s * u + c * v], axis=-1) + self.center

    def to_bed(self, xy: np.ndarray) -> np.ndarray:
        """Points on the slide as imaged, where they are on the bed (robot frame)."""
        t = math.radians(self.rotation_deg)
        c, s = math.cos(t), math.sin(t)
        p = np.asarray(xy, float) - self.center
        return np.column_stack([c * p[:, 0] - s * p[:, 1], s * p[:, 0] + c * p[:, 1]]) + (
            np.array(self.center) + [self.dx, self.dy])


class Mechanics:
    """The true gantry and yaw head: commanded machine position -> true contact pose.

    Machine X, Y carry the pivot (at ``(X, Y + r0)`` nominally, as ``PivotArm`` has it). The
    true carriage is ``(X, Y)`` plus the backlash lag, scaled per axis, with the Y axis tilted
    by the non-orthogonality; the arm is ``r0 + arm_length_error`` long at the commanded yaw
    plus the zero offset, and the contact line's midpoint sits ``contact_line_offset`` along
    the line from the arm's end. Backlash: an axis lags its command by its backlash after a
    move towards - and not after a move towards +, so it shows only on a reversal.
    """

    def __init__(self, errors: BenchErrors, r0_mm: float) -> None:
        self.e = errors
        self.r0 = r0_mm
        self.lag = np.zeros(2)  # the carriage's lag behind its command, mm
        a = math.radians(errors.xy_nonorthogonality_deg)
        self.axes = np.array([[1 + errors.x_scale_pct / 100, math.sin(a) * (
            1 + errors.y_scale_pct / 100)], [0.0, math.cos(a) * (1 + errors.y_scale_pct / 100)]])

    def moved(self, start: np.ndarray, end: np.ndarray) -> None:
        """A move from ``start`` to ``end`` (machine X, Y first): take up backlash."""
        for axis, b in ((0, self.e.backlash_x_mm), (1, self.e.backlash_y_mm)):
            if end[axis] < start[axis]:
                self.lag[axis] = b
            elif end[axis] > start[axis]:
                self.lag[axis] = 0.0

    def contact(self, x: float, y: float, yaw_deg: float) -> Pose:
        """The true contact pose (robot frame) for a machine X, Y, yaw."""
        cx, cy = self.axes @ (np.array([x, y]) + self.lag)
        t = math.radians(yaw_deg + self.e.yaw_zero_offset_deg)
        r, c = self.r0 + self.e.arm_length_error_mm, self.e.contact_line_offset_mm
        return Pose(cx + r * math.sin(t) + c * math.cos(t),
                    cy + self.r0 - r * math.cos(t) + c * math.sin(t),
                    yaw_deg + self.e.yaw_zero_offset_deg)

    def z_drift_mm(self, t_s: float) -> float:
        """How far the probe tips have drifted up (+) by time ``t_s``."""
        return self.e.z_drift_um_per_h * 1e-3 * t_s / 3600.0


@dataclass
class Contact:
    """One touchdown's electrical contact: its resistance and whether it is poor."""

    ohm: float
    poor: bool
    fixable: bool
    seat_overtravel_mm: float | None = None  # overtravel where it first came to rest

    @classmethod
    def draw(cls, errors: BenchErrors, rng: np.random.Generator) -> Contact:
        poor = bool(rng.random() < errors.poor_contact_rate)
        fixable = bool(rng.random() < POOR_FIX_P)
        ohm = errors.contact_median_ohm * float(np.exp(rng.normal(0.0, CONTACT_SIGMA)))
        return cls(ohm * (POOR_FACTOR if poor else 1.0), poor, fixable)

    def settle(self, overtravel_mm: float) -> None:
        """The probe came to rest pressed ``overtravel_mm`` in: pressing further may fix it."""
        if self.seat_overtravel_mm is None:
            self.seat_overtravel_mm = overtravel_mm
        elif self.poor and self.fixable and (
                overtravel_mm >= self.seat_overtravel_mm + POOR_FIX_MM - 1e-9):
            self.poor = False
            self.ohm /= POOR_FACTOR

    def reading(self, g_film: float, rng: np.random.Generator) -> float:
        """The conductance a four-point reading sees through this contact."""
        if g_film <= 0 or not self.ohm:
            return g_film
        g = 1.0 / (1.0 / g_film + FOUR_POINT_SERIES * self.ohm)
        if self.poor:
            g *= max(0.0, 1.0 + float(rng.normal(0.0, POOR_NOISE)))
        return g
