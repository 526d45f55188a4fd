"""The ``fourpoint`` end effector: a four-point probe with LEDs, measuring photoconductance.

One contact: validate the pose, move, touch down, let the contact settle, dark sweep, LEDs on
and settle, lit sweep, make the contact safe (source to 0 V and off, then LEDs off), lift. By
default the LEDs' decay runs while the probe lifts and travels: the next dark sweep waits only
for what is left of it. ``led_decay: in_contact`` waits it out before lifting instead (the
paper's strictly sequential procedure).
"""

from __future__ import annotations

import contextlib
import inspect
import logging
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np
from pydantic import AliasChoices, Field

from labflow import clock as clocks
from labflow.effector import ContactEffector, ContactParams, Lap, device_estimate
from labflow.geometry import Pose
from labflow.protocols import (
    ArraySpec,
    Contact,
    ContactMotion,
    FieldSpec,
    Film,
    Light,
    Measurement,
    MeasurementSchema,
    SourceMeter,
)
from labflow_fourpoint.analysis import QualityLimits, photoconductance

log = logging.getLogger("labflow.fourpoint")

PHASES = ("move", "touchdown", "contact_settle", "dark_wait", "dark_sweep", "led_settle",
          "lit_sweep", "safe", "decay_in_contact", "lift")


class FourPointParams(ContactParams):
    v_start: float = Field(-40.0, ge=-210, le=210, description="first sweep voltage")
    v_stop: float = Field(40.0, ge=-210, le=210, description="last sweep voltage")
    points: int = Field(40, ge=3, le=2500, description="voltages per sweep")
    sweep_mode: Literal["point", "buffered"] | None = Field(
        None, description="override the source meter's own mode"
    )
    channels: list[int] | None = Field(
        None, min_length=1, description="LED channels to light (default: all the board has)"
    )
    level: float = Field(1.0, gt=0, le=1, description="LED level while lit")
    contact_mm: float = Field(
        4.5, gt=0, validation_alias=AliasChoices("contact_mm", "probe_mm"),
        description="outer tip to outer tip ('probe_mm', its old name, is accepted too)")
    noise_floor_A: float = Field(1e-10, gt=0, description="current indistinguishable from none")
    min_r2: float = Field(0.98, ge=0, le=1, description="worse line fits flag a poor contact")
    verify_bias_V: float | None = Field(
        -40.0,
        ge=-210,
        le=210,
        description="touchdown is verified by current at this bias "
        "(when the positioner takes a verify callback); None trusts the positioner",
    )
    verify_floor_A: float = Field(2e-10, gt=0, description="a contact conducts more than this")
    contact_settle_s: float = Field(
        0.3, ge=0, le=60, description="wait after touchdown before the first sweep")
    contact_retries: int = Field(
        1, ge=0, le=5, description="times a contact interrupted by a device fault (a "
        "disconnect, an unrecovered timeout) is made safe and measured again")
    touch: Literal["verify", "onset"] = Field(
        "verify", description="verify: trust the positioner's surface estimate and check the "
        "contact with one reading; onset: find the surface by current onset at the verify bias "
        "(a reading per step), which also keeps the estimate tracking Z drift")
    height_map_points: int = Field(
        0, ge=0, le=25, description="touch-offs by current onset, spread over each slide's "
        "planned contacts, before its first contact (0: none)")
    height_map_fit: Literal["plane", "bilinear", "quadratic"] = Field(
        "plane", description="the surface fitted to them (3, 4 and 6 points at least)")
    led_decay: Literal["overlapped", "in_contact"] = Field(
        "overlapped",
        description="wait the LEDs' off-decay while lifting and moving on (overlapped), or "
        "in contact before lifting (in_contact: the paper's sequential procedure)",
    )


@dataclass
class Sweep:
    voltage: np.ndarray
    current: np.ndarray
    flags: list[str] = field(default_factory=list)


async def run_sweep(meter: Any, voltages: np.ndarray, mode: str | None) -> Sweep:
    """A sweep through any source meter; drivers with ``iv`` also report overflow/compliance."""
    if hasattr(meter, "iv"):
        r = await meter.iv(voltages, mode) if mode else await meter.iv(voltages)
        return Sweep(np.asarray(r.voltage), np.asarray(r.current), list(r.flags))
    return Sweep(np.asarray(voltages, float), np.asarray(await meter.sweep(voltages), float))


class FourPointProbe(ContactEffector):
    """``factory(devices, **params)``: roles ``motion`` (ContactMotion), ``meter``, ``light``."""

    name = "fourpoint"
    Params = FourPointParams
    roles = {"motion": ContactMotion, "meter": SourceMeter, "light": Light}
    # A fault mid-contact is left to make_safe, which makes the source safe before it lifts.
    lift_after_fault = False

    schema = MeasurementSchema(
        fields={
            "g_ph_S": FieldSpec("float", "S", "photoconductance: slope of I_light - I_dark vs V"),
            "g_dark_S": FieldSpec("float", "S", "dark conductance: slope of I_dark vs V"),
            "r2": FieldSpec("float", "", "R^2 of the photocurrent line fit"),
            "residual_A": FieldSpec("float", "A", "RMS residual of the photocurrent line fit"),
            "flags": FieldSpec("str", "", "comma-separated reasons the contact is suspect"),
            "contact_z_mm": FieldSpec("float", "mm", "height where the probe touched down"),
        },
        arrays={
            "voltage": ArraySpec("V", "sourced voltage at each point"),
            "i_dark": ArraySpec("A", "current in the dark"),
            "i_light": ArraySpec("A", "current under the LEDs"),
        },
    )

    def __init__(self, devices: dict[str, Any], **params: Any) -> None:
        super().__init__(devices, **params)
        p = self.p
        self.meter, self.light = devices["meter"], devices["light"]
        self.voltages = np.linspace(p.v_start, p.v_stop, p.points)
        self.limits = QualityLimits(p.noise_floor_A, p.min_r2)
        self.history: deque[dict[str, float]] = deque(maxlen=10_000)  # for `bench measure`

    # -- estimates for dry runs --

    @classmethod
    def estimate_in_contact_s(cls, graph: Any, params: Any) -> float | None:
        """Two sweeps (the meter's estimate), the LEDs' settle (the board's) and the contact
        settle."""
        sweep = device_estimate(graph, "meter", "estimate_sweep_s", params.points)
        settle = device_estimate(graph, "light", "estimate_settle_s")
        if sweep is None or settle is None:
            return None
        return 2 * sweep + settle + params.contact_settle_s

    # -- one contact --

    async def visit(self, film: Film, pose: Pose, index: int) -> Measurement:
        for attempt in range(self.p.contact_retries + 1):
            try:
                return await super().visit(film, pose, index)
            except Exception as exc:
                # A device fault mid-contact (a USB disconnect leaves the robot's position
                # unknown): make everything safe, then the whole contact again from the move,
                # which re-homes a reconnected positioner. A fault that persists stops the run.
                if attempt == self.p.contact_retries:
                    raise
                log.warning("contact %s #%d interrupted (%s): making safe, measuring it again",
                            film.id, index, exc)
                with contextlib.suppress(Exception):  # each step is tried; errors are logged
                    await self.make_safe()
        raise AssertionError("unreachable")

    async def in_contact(self, film: Film, pose: Pose, contact: Contact, lap: Lap) -> Any:
        clock = clocks.get()
        try:
            await clock.sleep(self.p.contact_settle_s)  # the spring-loaded tips come to rest
            lap("contact_settle")
            if hasattr(self.light, "wait_dark"):
                await self.light.wait_dark()  # what is left of the last contact's LED decay
            lap("dark_wait")
            dark = await run_sweep(self.meter, self.voltages, self.p.sweep_mode)
            lap("dark_sweep")
            await self._lights_on()
            lap("led_settle")
            lit = await run_sweep(self.meter, self.voltages, self.p.sweep_mode)
            lap("lit_sweep")
        finally:
            await self._safe_contact()
            lap("safe")
        if self.p.led_decay == "in_contact" and hasattr(self.light, "wait_dark"):
            await self.light.wait_dark()
            lap("decay_in_contact")
        return dark, lit

    def contact_done(self) -> None:
        self.history.append(dict(self.timing))

    async def touchdown(self) -> Contact:
        """Touch down: by current onset (``touch: onset``) where the positioner can sense;
        else, where it can retry deeper, let current decide contact."""
        if self.p.touch == "onset" and _takes(self.motion.touchdown, "sensor"):
            contact = await self.motion.touchdown(sensor=OnsetSensor(self))
            if not contact.ok:
                await self.meter.make_safe()
            return contact
        if self.p.verify_bias_V is not None and _takes(self.motion.touchdown, "verify"):
            return await self.motion.touchdown(verify=self._conducts)
        return await self.motion.touchdown()

    async def prepare_plan(self, poses: Sequence[Pose]) -> None:
        """Before a slide's first contact: touch off by current onset at
        ``height_map_points`` of its planned poses, spread over it, and have the positioner
        fit its surface estimate to them (it then tracks from there)."""
        mapper = getattr(self.motion, "map_surface", None)
        if not self.p.height_map_points or mapper is None or not poses:
            return
        try:
            await mapper(spread_out(poses, self.p.height_map_points), OnsetSensor(self),
                         self.p.height_map_fit)
        finally:
            await self.meter.make_safe()

    async def _current(self) -> float:
        """One reading at the verify bias (the sweep's start, so nothing jumps after)."""
        bias = float(self.p.v_start if self.p.verify_bias_V is None else self.p.verify_bias_V)
        if hasattr(self.meter, "measure_current"):
            return float(await self.meter.measure_current(bias))
        return float(np.asarray(await self.meter.sweep([bias]))[-1])

    async def _conducts(self) -> bool:
        """One reading at the verify bias; the source is made safe again if nothing flows."""
        if abs(await self._current()) > self.p.verify_floor_A:
            return True
        await self.meter.make_safe()  # the positioner is about to move Z
        return False

    async def _lights_on(self) -> None:
        channels = self.p.channels
        if channels is None:
            if hasattr(self.light, "set_all"):
                await self.light.set_all(self.p.level)
                return
            channels = list(range(1, int(getattr(self.light, "channels", 1)) + 1))
        if hasattr(self.light, "set_many"):
            await self.light.set_many(dict.fromkeys(channels, self.p.level))
        else:
            for c in channels:
                await self.light.set(c, self.p.level)

    async def _safe_contact(self) -> None:
        """Source to 0 V and off, then LEDs off; the second runs even if the first fails."""
        try:
            await self.meter.make_safe()
        finally:
            await self.light.off()

    def result(
        self, film: Film, index: int, pose: Pose, contact: Contact, readings: Any
    ) -> Measurement:
        dark, lit = readings
        z = contact.z_mm
        fit = photoconductance(
            dark.voltage, dark.current, lit.current, self.limits, _merge(dark.flags, lit.flags)
        )
        fields = {
            "g_ph_S": fit.g_ph_S,
            "g_dark_S": fit.g_dark_S,
            "r2": fit.r2,
            "residual_A": fit.residual_A,
            "flags": ",".join(fit.flags),
            "contact_z_mm": float("nan") if z is None else float(z),
        }
        arrays = {"voltage": dark.voltage, "i_dark": dark.current, "i_light": lit.current}
        status = "measured" if fit.ok else "flagged"
        reason = "" if fit.ok else "flagged: " + ", ".join(fit.flags)
        return Measurement(film.id, index, pose, status, fit.ok, reason, fields, arrays)

    # -- safety --

    async def make_safe(self) -> None:
        """Source to 0 V and off, LEDs off, then lift: each step tried even if one fails."""
        problems = []
        for name, step in (
            ("meter", self.meter.make_safe),
            ("light", self.light.off),
            ("motion", self.motion.lift),
        ):
            try:
                await step()
            except Exception as exc:
                log.error("make-safe: %s failed: %s", name, exc)
                problems.append(f"{name}: {exc}")
        if problems:
            raise RuntimeError("; ".join(problems))


class OnsetSensor:
    """The probe touches when a reading at the verify bias exceeds ``verify_floor_A`` (an
    overflow, NaN, counts as touching: the tips are on something that conducts)."""

    def __init__(self, probe: FourPointProbe) -> None:
        self.probe = probe

    async def touching(self) -> bool:
        current = abs(await self.probe._current())
        return not current <= self.probe.p.verify_floor_A


def spread_out(poses: Sequence[Pose], n: int) -> list[Pose]:
    """``n`` of ``poses`` spread over their extent: the four corners first (the extremes of
    -x-y, x+y, x-y and y-x, where a fitted surface would otherwise extrapolate), then each
    time the one farthest from those taken."""
    xy = np.array([(p.x, p.y) for p in poses])
    chosen: list[int] = []
    for direction in ((-1, -1), (1, 1), (1, -1), (-1, 1)):
        corner = int(np.argmax(xy @ direction))
        if corner not in chosen:
            chosen.append(corner)
    chosen = chosen[:n]
    gap = np.min([np.hypot(*(xy - xy[i]).T) for i in chosen], axis=0)
    while len(chosen) < min(n, len(poses)):
        chosen.append(int(np.argmax(gap)))
        gap = np.minimum(gap, np.hypot(*(xy - xy[chosen[-1]]).T))
    return [poses[i] for i in chosen]


def _takes(fn: Any, name: str) -> bool:
    try:
        return name in inspect.signature(fn).parameters
    except (TypeError, ValueError):
        return False


def _merge(*lists: Sequence[str]) -> list[str]:
    out: list[str] = []
    for flags in lists:
        out += [f for f in flags if f not in out]
    return out
