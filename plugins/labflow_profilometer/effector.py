"""The ``profilometer`` end effector: the film's thickness profile along a contact line.

The same poses as the four-point probe (the same core contact check and rules), so a recipe
maps thickness where photoconductance is measured. One contact: validate, move, touch down,
one stroke scan, lift.

A stylus reads height, not thickness, so the stroke is longer than the contact: it runs off
the film onto the glass at both ends, as a drop-cast step is measured by hand. The glass
samples just outside the film's outline give a straight baseline (which absorbs the slide's
local tilt), and thickness is the height above it, reported along the contact segment.
"""

from __future__ import annotations

import logging
from typing import Any

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from labflow import clock as clocks
from labflow.geometry import ContactRules, Pose, check_contact
from labflow.protocols import ArraySpec, FieldSpec, Film, Measurement, MeasurementSchema

log = logging.getLogger("labflow.profilometer")


class ProfilometerParams(BaseModel):
    model_config = ConfigDict(extra="forbid")
    contact_mm: float = Field(4.5, gt=0, description="the contact segment the profile reports")
    scan_mm: float = Field(12.0, gt=0, description="stroke, centred on the pose, across the film")
    points: int = Field(241, ge=3, le=2000, description="readings along the stroke")
    glass_margin_mm: float = Field(0.2, ge=0, description="glass samples start this far out")
    glass_window_mm: float = Field(1.5, gt=0, description="... and end this far out")
    edge_clearance_mm: float = Field(0.5, ge=0)
    min_separation_mm: float = Field(0.5, ge=0)
    yaw_min_deg: float = 0.0
    yaw_max_deg: float = 44.0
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


class Profilometer:
    """``factory(devices, **params)``: roles ``motion`` (ContactMotion) and ``gauge``."""

    Params = ProfilometerParams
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
        p = ProfilometerParams(**params)
        missing = [r for r in ("motion", "gauge") if r not in devices]
        if missing:
            raise ValueError(f"profilometer needs devices for roles: {', '.join(missing)}")
        if p.scan_mm <= p.contact_mm:
            raise ValueError("the scan must be longer than the contact, to reach the glass")
        self.p = p
        self.motion, self.gauge = devices["motion"], devices["gauge"]
        self.rules = ContactRules(
            p.contact_mm, p.edge_clearance_mm, p.min_separation_mm, p.yaw_min_deg, p.yaw_max_deg
        )
        self.timing: dict[str, float] = {}

    @staticmethod
    def estimate_contact_s(graph: Any) -> float:
        """The stroke at the gauge's scan speed, Z down and up, and a typical short move."""
        from labflow.kinematics import MotionModel

        recipe = graph.recipe
        p = ProfilometerParams.model_validate(recipe.effector.params)
        name = recipe.effector.devices.get("gauge")
        gauge = dict(recipe.devices[name].params) if name in recipe.devices else {}
        model = MotionModel()
        move = model.move_time(Pose(0, 0, 0), Pose(5.0, 0, 20.0))
        return p.scan_mm / gauge.get("scan_speed_mm_s", 5.0) + move + 2 * model.z_time(2.0)

    async def measure(self, film: Film, pose: Pose, index: int) -> Measurement:
        verdict = check_contact(pose, film.region, rules=self.rules)
        if not verdict:  # never touched: stored as skipped with its reason
            return Measurement(film.id, index, pose, "skipped", False, reason=verdict.reason)
        clock = clocks.get()
        t = clock.now()
        if getattr(self.motion, "homed", True) is False:
            await self.motion.home()
        await self.motion.move_to(pose)
        contact = await self.motion.touchdown()
        self.timing = {"move_touchdown": clock.now() - t}
        if not contact.ok:
            await self.motion.lift()
            reason = f"no contact: {contact.reason}" if contact.reason else "no contact"
            return Measurement(film.id, index, pose, "failed", False, reason=reason)
        t = clock.now()
        try:
            s, height = await self.gauge.scan(self.p.scan_mm, self.p.points)
        finally:
            await self.motion.lift()
        self.timing["scan_lift"] = clock.now() - t
        return self._result(film, index, pose, np.asarray(s), np.asarray(height))

    def glass_mask(self, film: Film, pose: Pose, s: np.ndarray) -> np.ndarray:
        """Samples a little outside the film's outline (and not so far out as a neighbour)."""
        t = np.radians(pose.theta_deg)
        pts = np.column_stack([pose.x + s * np.cos(t), pose.y + s * np.sin(t)])
        outside = np.array([-film.region.clearance(p, p) for p in pts])
        return (outside >= self.p.glass_margin_mm) & (outside <= self.p.glass_window_mm)

    def _result(
        self, film: Film, index: int, pose: Pose, s: np.ndarray, height_mm: np.ndarray
    ) -> Measurement:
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
