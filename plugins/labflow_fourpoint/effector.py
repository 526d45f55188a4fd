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
from pydantic import BaseModel, ConfigDict, Field

from labflow import clock as clocks
from labflow.geometry import ContactRules, Pose, check_contact
from labflow.protocols import ArraySpec, FieldSpec, Film, Measurement, MeasurementSchema
from labflow_fourpoint.analysis import QualityLimits, photoconductance

log = logging.getLogger("labflow.fourpoint")

PHASES = ("move", "touchdown", "contact_settle", "dark_wait", "dark_sweep", "led_settle",
          "lit_sweep", "safe", "decay_in_contact", "lift")


class FourPointParams(BaseModel):
    model_config = ConfigDict(extra="forbid")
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
    probe_mm: float = Field(4.5, gt=0, description="outer tip to outer tip")
    edge_clearance_mm: float = Field(0.5, ge=0)
    min_separation_mm: float = Field(0.5, ge=0)
    yaw_min_deg: float = 0.0
    yaw_max_deg: float = 44.0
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


class FourPointProbe:
    """``factory(devices, **params)``: roles ``motion`` (ContactMotion), ``meter``, ``light``."""

    Params = FourPointParams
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
        p = FourPointParams(**params)
        missing = [r for r in ("motion", "meter", "light") if r not in devices]
        if missing:
            raise ValueError(f"fourpoint needs devices for roles: {', '.join(missing)}")
        self.p = p
        self.motion, self.meter, self.light = devices["motion"], devices["meter"], devices["light"]
        self.voltages = np.linspace(p.v_start, p.v_stop, p.points)
        self.rules = ContactRules(
            p.probe_mm, p.edge_clearance_mm, p.min_separation_mm, p.yaw_min_deg, p.yaw_max_deg
        )
        self.limits = QualityLimits(p.noise_floor_A, p.min_r2)
        self.timing: dict[str, float] = {}  # seconds per phase of the last contact (modelled)
        self.history: deque[dict[str, float]] = deque(maxlen=10_000)  # for `bench measure`

    # -- estimates for dry runs --

    @staticmethod
    def estimate_contact_s(graph: Any) -> float:
        """Modelled seconds per contact: two sweeps, the LED settle, the contact settle, Z down
        and up, a short move (5 mm with a 20 degree turn, typical between neighbouring
        contacts)."""
        from labflow.kinematics import MotionModel

        recipe = graph.recipe
        p = FourPointParams.model_validate(recipe.effector.params)
        meter = _device_params(recipe, "meter")
        light = _device_params(recipe, "light")
        # 50 Hz mains, the slower case: the instrument's own frequency is only known once open.
        # Autozero doubles the conversions (the timing model in docs/simulator.md).
        reading = 2 * meter.get("nplc", 1.0) / 50.0 + meter.get("source_delay_s", 0.25) + 0.002
        model = MotionModel()
        move = model.move_time(Pose(0, 0, 0), Pose(5.0, 0, 20.0))
        z = 2 * model.z_time(2.0)
        settle = light.get("settle_s", 1.0) + p.contact_settle_s
        return 2 * p.points * reading + settle + move + z

    # -- one contact --

    async def measure(self, film: Film, pose: Pose, index: int) -> Measurement:
        verdict = check_contact(pose, film.region, rules=self.rules)
        if not verdict:  # never touched: stored as skipped with its reason
            return Measurement(film.id, index, pose, "skipped", False, reason=verdict.reason)
        for attempt in range(self.p.contact_retries + 1):
            try:
                return await self._contact(film, pose, index)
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

    async def _contact(self, film: Film, pose: Pose, index: int) -> Measurement:
        clock = clocks.get()
        self.timing = {}
        mark = clock.now()

        def lap(phase: str) -> None:
            nonlocal mark
            now = clock.now()
            self.timing[phase] = now - mark
            mark = now

        if getattr(self.motion, "homed", True) is False:  # a fresh or re-plugged positioner
            await self.motion.home()
            lap("home")
        await self.motion.move_to(pose)
        lap("move")
        contact = await self._touchdown()
        lap("touchdown")
        if not contact.ok:
            await self.motion.lift()
            lap("lift")
            reason = f"no contact: {contact.reason}" if contact.reason else "no contact"
            return Measurement(film.id, index, pose, "failed", False, reason=reason)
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
        await self.motion.lift()
        lap("lift")
        self.history.append(dict(self.timing))
        return self._result(film, index, pose, contact.z_mm, dark, lit)

    async def _touchdown(self) -> Any:
        """Touch down; where the positioner can retry deeper, let current decide contact."""
        if self.p.verify_bias_V is not None and _takes(self.motion.touchdown, "verify"):
            return await self.motion.touchdown(verify=self._conducts)
        return await self.motion.touchdown()

    async def _conducts(self) -> bool:
        """One reading at the verify bias; the source is made safe again if nothing flows."""
        bias = float(self.p.verify_bias_V or 0.0)
        if hasattr(self.meter, "measure_current"):
            current = await self.meter.measure_current(bias)
        else:
            current = float(np.asarray(await self.meter.sweep([bias]))[-1])
        if abs(current) > self.p.verify_floor_A:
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

    def _result(
        self, film: Film, index: int, pose: Pose, z: float | None, dark: Sweep, lit: Sweep
    ) -> Measurement:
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


def _device_params(recipe: Any, role: str) -> dict[str, Any]:
    name = recipe.effector.devices.get(role)
    dev = recipe.devices.get(name) if name else None
    return dict(dev.params) if dev else {}
