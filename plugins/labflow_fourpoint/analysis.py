"""Photocurrent and photoconductance from a dark and a lit I-V sweep, with quality flags.

I_ph = I_light - I_dark at each voltage, and G_ph is the least-squares slope of I_ph against V
(with an offset, so a small bias current does not tilt the slope). A suspect contact is
flagged, and a flagged contact never reports a G_ph: a number that looks like a result but is
an open circuit or a bad contact would poison the map.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np


@dataclass(frozen=True)
class QualityLimits:
    """When a contact's sweeps are not to be believed."""

    noise_floor_A: float = 1e-10  # currents below this are indistinguishable from no contact
    min_r2: float = 0.98  # a poor (non-ohmic, intermittent) contact fits a line badly
    min_span: float = 20.0  # photocurrent must span this many noise floors over the sweep


@dataclass
class Photoconductance:
    g_ph_S: float
    g_dark_S: float
    r2: float
    residual_A: float  # RMS residual of the I_ph line fit
    flags: list[str] = field(default_factory=list)

    @property
    def ok(self) -> bool:
        return not self.flags


def line_fit(v: np.ndarray, i: np.ndarray) -> tuple[float, float, float]:
    """Least-squares slope, R^2 and RMS residual of ``i`` against ``v`` (with an offset)."""
    a = np.column_stack([v, np.ones_like(v)])
    (slope, offset), *_ = np.linalg.lstsq(a, i, rcond=None)
    resid = i - (slope * v + offset)
    ss_res = float(resid @ resid)
    ss_tot = float(((i - i.mean()) ** 2).sum())
    r2 = 1.0 - ss_res / ss_tot if ss_tot > 0 else 0.0
    return float(slope), r2, math.sqrt(ss_res / len(v))


def photoconductance(
    v: np.ndarray,
    i_dark: np.ndarray,
    i_light: np.ndarray,
    limits: QualityLimits = QualityLimits(),
    instrument_flags: list[str] | None = None,
) -> Photoconductance:
    """Fit G_ph and judge the contact; ``g_ph_S`` is NaN whenever a flag is raised."""
    v, i_dark, i_light = (np.asarray(x, float) for x in (v, i_dark, i_light))
    flags = list(instrument_flags or [])
    good = np.isfinite(v) & np.isfinite(i_dark) & np.isfinite(i_light)
    if good.sum() < 3:
        return Photoconductance(math.nan, math.nan, math.nan, math.nan, flags + ["no-data"])
    v, i_dark, i_light = v[good], i_dark[good], i_light[good]
    i_ph = i_light - i_dark
    g_ph, r2, resid = line_fit(v, i_ph)
    g_dark = line_fit(v, i_dark)[0]
    floor = limits.noise_floor_A
    if max(np.abs(i_dark).max(), np.abs(i_light).max()) < floor * limits.min_span:
        flags.append("open-circuit")
    elif np.ptp(i_ph) < floor * limits.min_span:
        flags.append("noise-floor")
    elif r2 < limits.min_r2:
        flags.append("poor-contact")
    if g_ph <= 0 and "open-circuit" not in flags:
        flags.append("no-photoresponse")
    value = g_ph if not flags else math.nan
    return Photoconductance(value, g_dark if not flags else math.nan, r2, resid, flags)


def contact_spread(currents: np.ndarray) -> float:
    """The relative scatter of repeated readings at one level: std / |mean| (inf at 0 A,
    NaN when any reading is missing)."""
    i = np.asarray(currents, float)
    if len(i) < 2 or not np.isfinite(i).all():
        return math.nan
    mean = abs(float(i.mean()))
    return float(i.std(ddof=1)) / mean if mean > 0 else math.inf


def poor_contact(currents: np.ndarray, max_spread: float, noise_a: float) -> bool:
    """Whether repeated readings at one level say the contact is poor (noisy, intermittent):
    they scatter by more than ``max_spread`` of their mean *and* by more than three times a
    good contact's reading noise ``noise_a``, so a small current's own noise is never taken
    for a poor contact. Readings that are missing (overflow) are left to the sweeps."""
    i = np.asarray(currents, float)
    if len(i) < 2 or not np.isfinite(i).all():
        return False
    return bool(i.std(ddof=1) > 3.0 * noise_a and contact_spread(i) > max_spread)
