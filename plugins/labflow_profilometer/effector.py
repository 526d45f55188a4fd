"""The ``profilometer`` end effector: the film's thickness profile along a contact line.

The same poses as the four-point probe (the same core contact check and rules), so a recipe
maps thickness where photoconductance is measured. One contact: validate, move, touch down,
one stroke scan, lift (the steps of :class:`labflow.effector.ContactEffector`).

A stylus reads height, not thickness, so the stroke is longer than the contact: it runs off
the film onto the glass at both ends, as a drop-cast step is measured by hand. The glass
samples just outside the film's outline give a straight baseline (which absorbs the slide's
local tilt), and thickness is the height above it, reported along the contact segment.
"""

from __future__ import annotations

import logging
from typing import Any, Protocol, runtime_checkable

import numpy as np
from pydantic import Field

from labflow.effector import ContactEffector, ContactParams, Lap, device_estimate
from labflow.geometry import Pose
from labflow.protocols import (
    ArraySpec,
    Contact,
    ContactMotion,
    FieldSpec,
    Film,
    Measurement,
    MeasurementSchema,
)

log = logging.getLogger("labflow.profilometer")


@runtime_checkable
class StrokeGauge(Protocol):
    """A height gauge on the head that scans a stroke along the head's yaw."""

    async def scan(self, length_mm: float, points: int) -> tuple[np.ndarray, np.ndarray]: ...


class ProfilometerParams(ContactParams):
    contact_mm: float = Field(4.5, gt=0, description="the contact segment the profile reports")
    scan_mm: float = Field(12.0, gt=0, description="stroke, centred on the pose, across the film")
    points: int = Field(241, ge=3, le=2000, description="readings along the stroke")
    glass_margin_mm: float = Field(0.2, ge=0, description="glass samples start this far out")
    glass_window_mm: float = Field(1.5, gt=0, description="... and end this far out")
    bare_um: float = Field(1.0, ge=0, description="thinner than this reads as bare glass")


def baseline(s: np.ndarray, h: np.ndarray, glass: np.ndarray) -> tuple[np.ndarray, list[str]]:
    """The glass height under every sample: a line through glass samples on both sides."""
    good = glass & np.isfinite(h)
    left, right = good & (s < 0), good & (s > 0)
    if left.sum() >= 2 and right.sum() >= 2:
        slope, offset = np.polyfit(s[good], h[good], 1)
        return slope * s + offset, []
    if good.any():  # one side only: no tilt correction, so the result is suspect
        return np.full_like(s, np.median(h[good])), ["one-sided-baseline"]
    return np.full_like(s, np.nan), ["no-baseline"]


class Profilometer(ContactEffector):
    """``factory(devices, **params)``: roles ``motion`` (ContactMotion) and ``gauge``."""

    name = "profilometer"
    Params = ProfilometerParams
    roles = {"motion": ContactMotion, "gauge": StrokeGauge}

    schema = MeasurementSchema(
        fields={
            "thickness_mean_um": FieldSpec("float", "um", "mean thickness along the contact"),
            "thickness_median_um": FieldSpec("float", "um", "median thickness"),
            "thickness_min_um": FieldSpec("float", "um", "thinnest point"),
            "thickness_max_um": FieldSpec("float", "um", "thickest point (a coffee ring shows)"),
            "thickness_std_um": FieldSpec("float", "um", "spread along the contact"),
            "flags": FieldSpec("str", "", "comma-separated reasons the profile is suspect"),
        },
        arrays={
            "position_mm": ArraySpec("mm", "along the contact, from its midpoint"),
            "thickness_um": ArraySpec("um", "film thickness at each position"),
            "scan_position_mm": ArraySpec("mm", "along the whole stroke, from its midpoint"),
            "scan_height_um": ArraySpec("um", "height above the glass baseline, whole stroke"),
        },
    )

    def __init__(self, devices: dict[str, Any], **params: Any) -> None:
        super().__init__(devices, **params)
        if self.p.scan_mm <= self.p.contact_mm:
            raise ValueError("the scan must be longer than the contact, to reach the glass")
        self.gauge = devices["gauge"]

    @classmethod
    def estimate_in_contact_s(cls, graph: Any, params: Any) -> float | None:
        """The stroke, at the gauge's scan speed (its own estimate)."""
        return device_estimate(graph, "gauge", "estimate_scan_s", params.scan_mm)

    async def in_contact(self, film: Film, pose: Pose, contact: Contact, lap: Lap) -> Any:
        s, height = await self.gauge.scan(self.p.scan_mm, self.p.points)
        lap("scan")
        return np.asarray(s), np.asarray(height)

    def glass_mask(self, film: Film, pose: Pose, s: np.ndarray) -> np.ndarray:
        """Samples a little outside the film's outline (and not so far out as a neighbour)."""
        t = np.radians(pose.theta_deg)
        pts = np.column_stack([pose.x + s * np.cos(t), pose.y + s * np.sin(t)])
        outside = np.array([-film.region.clearance(p, p) for p in pts])
        return (outside >= self.p.glass_margin_mm) & (outside <= self.p.glass_window_mm)

    def result(self, film: Film, index: int, pose: Pose, contact: Contact,
               readings: Any) -> Measurement:
        s, height_mm = readings
        base, flags = baseline(s, height_mm, self.glass_mask(film, pose, s))
        above_um = (height_mm - base) * 1000.0
        on_contact = np.abs(s) <= self.p.contact_mm / 2 + 1e-9
        profile = above_um[on_contact]
        good = profile[np.isfinite(profile)]
        if np.isnan(height_mm[on_contact]).any():
            flags.append("unreadable-points")
        if good.size == 0:
            flags.append("no-data")
            good = np.array([np.nan])
        elif (good < self.p.bare_um).any():
            flags.append("bare-glass")  # the contact crosses bare glass: not the film's
        fields = {
            "thickness_mean_um": float(np.mean(good)),
            "thickness_median_um": float(np.median(good)),
            "thickness_min_um": float(np.min(good)),
            "thickness_max_um": float(np.max(good)),
            "thickness_std_um": float(np.std(good)),
            "flags": ",".join(flags),
        }
        arrays = {
            "position_mm": s[on_contact],
            "thickness_um": profile,
            "scan_position_mm": s,
            "scan_height_um": above_um,
        }
        ok = not flags
        status = "measured" if ok else "flagged"
        reason = "" if ok else "flagged: " + ", ".join(flags)
        return Measurement(film.id, index, pose, status, ok, reason, fields, arrays)

    async def make_safe(self) -> None:
        """Lift the head (the gauge's stroke ends with its scan; nothing else is live)."""
        await self.motion.lift()
