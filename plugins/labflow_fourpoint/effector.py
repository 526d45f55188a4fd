"""The ``fourpoint`` end effector: a four-point probe with LEDs, measuring photoconductance.

One contact: validate the pose, move, touch down, let the contact settle, check the contact,
dark sweep, LEDs on and settle, lit sweep, make the contact safe (source to 0 V and off, then
LEDs off), lift. By default the LEDs' decay runs while the probe lifts and travels: the next
dark sweep waits only for what is left of it. ``led_decay: in_contact`` waits it out before
lifting instead (the paper's strictly sequential procedure).

**Contact check** (``contact_check``): before the sweeps, a burst of quick readings at the
bias the touchdown left on. A poor contact (noisy, intermittent) scatters far more than the
instrument does; it is pressed ``press_mm`` further (within the positioner's overtravel limit),
then lifted and re-seated up to ``reseats`` times, and if it is still poor it is measured and
flagged ``poor-contact``.

**LED drift** (``drift_reference``): the first good contact of each slide is its reference,
re-measured (a short lit sweep) every ``drift_every`` contacts; each G_ph is divided by the
intensity tracked so far (:mod:`labflow_fourpoint.drift`), ``g_ph_raw_S`` keeps what was
measured.
"""

from __future__ import annotations

import asyncio
import contextlib
import inspect
import logging
import math
from collections import deque
from collections.abc import Awaitable, Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np
from pydantic import AliasChoices, Field, model_validator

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
from labflow_fourpoint.adaptive_sweep import SweepParams, SweepRecord, adaptive_sweeps
from labflow_fourpoint.analysis import (
    QualityLimits,
    contact_spread,
    line_fit,
    photoconductance,
    poor_contact,
)
from labflow_fourpoint.drift import LedDrift, Reference

log = logging.getLogger("labflow.fourpoint")

PHASES = ("move", "touchdown", "contact_settle", "dark_wait", "contact_check", "dark_sweep",
          "led_settle", "lit_sweep", "safe", "lit_transfer", "decay_in_contact", "lift")
DRIFT_FLAG = 0.02  # LED intensity off its start by more than this is flagged in the summary
APPROACH_MM = 1.0  # a reference is approached from this far off in -X and -Y, every time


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
    query_lead_s: float = Field(
        0.03, ge=0, le=0.1, description="a query that follows a wait (the contact settle, "
        "the LEDs' settle or decay) is sent this long before the wait ends: the meter's "
        "turnaround, so that its first reading comes as the wait ends")
    touch: Literal["verify", "onset"] = Field(
        "verify", description="verify: trust the positioner's surface estimate and check the "
        "contact with one reading; onset: find the surface by current onset at the verify bias "
        "(a reading per step), which also keeps the estimate tracking Z drift")
    onset_nplc: float = Field(
        0.2, ge=0.01, le=10, description="integration of a current-onset reading, in NPLC "
        "(taken without source delay: the bias is held while the tips come down)")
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
    contact_check: bool = Field(
        True, description="judge each touchdown by a burst of quick readings before the "
        "sweeps; a poor one is pressed further, then re-seated")
    check_readings: int = Field(8, ge=3, le=100, description="readings in a contact check")
    check_nplc: float = Field(0.1, ge=0.01, le=10, description="their integration, in NPLC")
    check_max_spread: float = Field(
        0.05, gt=0, description="relative scatter of the check's readings above which a "
        "contact is poor")
    check_noise_A: float = Field(
        4e-11, gt=0, description="a good contact's reading noise in a check: scatter within "
        "three times this is the instrument's own")
    press_mm: float = Field(0.06, ge=0, le=0.2, description="how much further a poor contact "
                            "is pressed (the positioner keeps its overtravel limit)")
    reseats: int = Field(2, ge=0, le=5, description="lifts and touchdowns for a contact that "
                         "pressing did not fix")
    drift_reference: bool = Field(
        True, description="track the LEDs' intensity on a reference contact per slide and "
        "correct G_ph for it")
    drift_every: int = Field(25, ge=1, le=100_000,
                             description="contacts between re-measures of the reference")
    drift_points: int = Field(5, ge=2, le=2500, description="points of a re-measure's lit sweep")
    drift_settle_s: float = Field(
        1.0, ge=0, le=60, description="extra wait under the LEDs before a re-measure's sweep: "
        "its few points must see the light fully risen, or the rise reads as a loss")
    sweep: SweepParams = Field(
        SweepParams(), description="full (the paper's sweep) or adaptive: "
        "{mode: adaptive, tolerance: 0.01, min_points: 8, max_points: 20, max_bend: 0.01}")

    @model_validator(mode="after")
    def _adaptive_fits(self) -> FourPointParams:
        if self.sweep.mode == "adaptive" and self.sweep.max_points >= self.points:
            raise ValueError(f"sweep.max_points ({self.sweep.max_points}) must be below "
                             f"points ({self.points}): past it the full sweep is taken")
        return self


@dataclass
class Sweep:
    voltage: np.ndarray
    current: np.ndarray
    flags: list[str] = field(default_factory=list)


@dataclass
class Seat:
    """What the contact check found and did at one contact."""

    checks: int = 0
    pressed: bool = False
    reseats: int = 0
    poor: bool = False
    spread: float = math.nan  # relative scatter of the last check's readings
    flags: list[str] = field(default_factory=list)  # the meter's (overflow, compliance)
    failed: str = ""  # a re-seat's touchdown that made no contact: why

    @property
    def verdict(self) -> str:
        if not self.checks:
            return ""
        if self.poor:
            return "poor"
        return "reseated" if self.reseats else "pressed" if self.pressed else "good"


@dataclass
class Readings:
    """What one contact's work in contact gave :meth:`FourPointProbe.result`."""

    dark: Sweep | None
    lit: Sweep | None
    seat: Seat
    contact: Contact  # the contact as it was measured (pressed or re-seated)
    lit_s: float = math.nan  # the LEDs' lit time at the middle of the lit sweep
    sweep: SweepRecord | None = None  # what the adaptive sweep did (None: the full sweep)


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
            "contact_check": FieldSpec("str", "", "the contact check: good, pressed (fixed by "
                                       "pressing), reseated, poor; empty when off"),
            "contact_pressed": FieldSpec("bool", "", "a poor contact was pressed further"),
            "contact_reseats": FieldSpec("int", "", "lifts and touchdowns to re-seat it"),
            "check_spread": FieldSpec("float", "", "relative scatter of the last check"),
            "g_ph_raw_S": FieldSpec("float", "S", "G_ph as measured, before the LED drift"),
            "led_intensity": FieldSpec("float", "", "LED intensity G_ph was divided by, "
                                       "relative to the run's first reference contact"),
            "led_sample": FieldSpec("float", "", "intensity the reference re-measure just "
                                    "before this contact gave (NaN: none)"),
            "led_reference": FieldSpec("bool", "", "this contact is its slide's reference"),
            # Only with sweep mode adaptive:
            "sweep_points": FieldSpec("int", "", "voltages per curve in the stored sweep"),
            "sweep_taken": FieldSpec("int", "", "readings taken, dark and lit, adaptive and "
                                     "full"),
            "sweep_fell_back": FieldSpec("bool", "", "the adaptive sweep fell back to the full"),
            "sweep_reason": FieldSpec("str", "", "why it fell back (nonlinear dark, "
                                      "hysteretic lit, interval, compliance dark, ...), or "
                                      "'no signal'; empty when it stopped within tolerance"),
            "g_ph_ci_rel": FieldSpec("float", "", "G_ph's 95 % half-width over G_ph at the "
                                     "adaptive sweep's last stage"),
        },
        arrays={
            "voltage": ArraySpec("V", "sourced voltage at each point"),
            "i_dark": ArraySpec("A", "current in the dark"),
            "i_light": ArraySpec("A", "current under the LEDs"),
            "adaptive_voltage": ArraySpec("V", "an adaptive sweep's points before it fell "
                                          "back, in the order taken"),
            "adaptive_i_dark": ArraySpec("A", "their dark currents (NaN: not reached)"),
            "adaptive_i_light": ArraySpec("A", "their lit currents (NaN: not reached)"),
        },
    )

    def __init__(self, devices: dict[str, Any], **params: Any) -> None:
        super().__init__(devices, **params)
        p = self.p
        self.meter, self.light = devices["meter"], devices["light"]
        self.voltages = np.linspace(p.v_start, p.v_stop, p.points)
        self.limits = QualityLimits(p.noise_floor_A, p.min_r2)
        self.history: deque[dict[str, float]] = deque(maxlen=10_000)  # for `bench measure`
        ends = (p.v_start, p.v_stop)
        self.check_level = p.verify_bias_V if p.verify_bias_V is not None else max(ends, key=abs)
        self.drift = LedDrift()
        self.reference: Reference | None = None  # this slide's, once it has a good contact
        self.since_reference = 0  # contacts since the reference was last measured
        self.lit_total_s = 0.0  # the LEDs' lit time over this effector's life
        self._lit_since: float | None = None
        self._sample = math.nan  # a re-measure's intensity, for the next stored contact
        self._plan: list[Pose] = []  # this slide's poses to measure, in order

    # -- estimates for dry runs --

    @classmethod
    def estimate_in_contact_s(cls, graph: Any, params: Any) -> float | None:
        """Two sweeps (the meter's estimate), the LEDs' settle (the board's) and the contact
        settle; the contact check's burst, and a share of the reference's re-measure (its
        short lit sweep and the LEDs' settle, once in ``drift_every`` contacts)."""
        points = params.sweep.min_points if params.sweep.mode == "adaptive" else params.points
        sweep = device_estimate(graph, "meter", "estimate_sweep_s", points)
        settle = device_estimate(graph, "light", "estimate_settle_s")
        short = device_estimate(graph, "meter", "estimate_sweep_s", params.drift_points)
        if sweep is None or settle is None or short is None:
            return None
        check = params.check_readings * (2 * params.check_nplc / 50 + 0.007)  # 50 Hz, sent
        drift = ((settle + params.drift_settle_s + short) / params.drift_every
                 if params.drift_reference else 0.0)
        return (2 * sweep + settle + params.contact_settle_s
                + (check if params.contact_check else 0.0) + drift)

    # -- one contact --

    async def measure(self, film: Film, pose: Pose, index: int) -> Measurement:
        if self.p.drift_reference and self.reference is not None and (
                self.since_reference >= self.p.drift_every):
            self._sample = await self._remeasure_reference()
        m = await super().measure(film, pose, index)
        if "led_sample" in m.fields:  # stored with this contact
            self._sample = math.nan
        return m

    async def plan_done(self, batch: str) -> None:
        """A slide's last contact is done: the next slide takes a reference of its own."""
        self.reference, self.since_reference = None, 0
        self._plan = []
        if self._lit_since is not None:  # kept on for a re-measure this slide will not make
            await self.light.off()
            self._lights_out()

    async def visit(self, film: Film, pose: Pose, index: int) -> Measurement:
        for attempt in range(self.p.contact_retries + 1):
            try:
                if self.p.drift_reference and self.reference is None:
                    await self._approach(pose)  # it may become the reference: come as again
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
        safe = False
        try:
            await self._dark()  # the decay runs on through the settle and the check
            await self._settle()  # the spring-loaded tips come to rest
            lap("contact_settle")
            contact, seat = await self._seat(contact)
            lap("contact_check")
            self._book_lead("contact_settle", "contact_check")
            if seat.failed:
                return Readings(None, None, seat, contact)
            await self._wait_dark()  # what is left of the decay, before the dark sweep
            lap("dark_wait")
            record: SweepRecord | None = None
            if self.p.sweep.mode == "full":
                dark, lit, lit_s = await self._overlapped_sweeps(pose, lap)
                safe = True
            else:  # the adaptive sweep, its own way (the transfers in its sweeps)
                out = await adaptive_sweeps(self, self.p.sweep, self.voltages, self.limits, lap)
                dark, lit, lit_s, record = (Sweep(*out.dark), Sweep(*out.lit), out.lit_s,
                                            out.record)
        finally:
            if not safe:
                await self._safe_contact()
                lap("safe")
        if self.p.led_decay == "in_contact" and hasattr(self.light, "wait_dark"):
            await self.light.wait_dark()
            lap("decay_in_contact")
        return Readings(dark, lit, seat, contact, lit_s, record)

    async def _overlapped_sweeps(self, pose: Pose, lap: Lap) -> tuple[Sweep, Sweep, float]:
        """The paper's sweeps, the contact made safe after them. A meter that keeps a sweep's
        readings in its buffer sends them back while the LEDs settle (dark), and while the
        probe lifts and moves on to the next pose (lit), once the contact is safe."""
        async def lights_on() -> None:  # while the dark readings come back
            await self._lights_on(settle=False)

        dark = await self._sweep(lights_on, lap, "dark_sweep")
        await self._wait_lit()
        lap("led_settle")
        start = self._lit_now()
        lit_end: list[float] = []
        # A re-measure of the reference comes next: keep the LEDs on for it, risen.
        keep_lit = self._remeasure_next() and self.p.led_decay == "overlapped"

        async def make_safe() -> None:
            lit_end.append(self._lit_now())
            await (self.meter.make_safe() if keep_lit else self._safe_contact())
            lap("safe")

        async def lift() -> None:  # and on to the next contact, while the readings return
            if keep_lit or not await self._go_on(pose):
                await self.motion.lift()  # (a move on lifts first, or as it goes on a hop)

        during = lift if self.p.led_decay == "overlapped" else _nothing
        lit = await self._sweep(during, lap, "lit_sweep", before=make_safe)
        lap("lit_transfer")
        self._book_lead("led_settle", "lit_sweep")
        return dark, lit, 0.5 * (start + lit_end[0])

    async def full_sweeps(self, lap: Lap) -> tuple[Sweep, Sweep, float]:
        """The paper's sweeps, LEDs off to on: every voltage dark, then every one lit (the
        adaptive sweep's fallback). The dark readings come back while the LEDs settle, as in
        a full-sweep contact, so a film whose current remembers its bias (a hysteretic one)
        sees the same timing either way; the contact stays in place after the lit ones."""
        dark = await self._sweep(self._lights_on, lap, "dark_sweep")
        lap("led_settle")
        start = self._lit_now()
        lit = await self._sweep(_nothing, lap, "lit_sweep")
        lit_s = 0.5 * (start + self._lit_now())
        return dark, lit, lit_s

    # -- the adaptive sweep's host (adaptive_sweep.Host) --

    async def list_sweep(self, voltages: np.ndarray) -> Sweep:
        """The voltages in the order given: the meter's list sweep where it has one."""
        if hasattr(self.meter, "list_sweep"):
            r = await self.meter.list_sweep(voltages)
            return Sweep(np.asarray(r.voltage), np.asarray(r.current), list(r.flags))
        return await run_sweep(self.meter, voltages, "point")

    async def lights(self, on: bool) -> None:
        """On and settled, or off and dark again (the decay waited out)."""
        if on:
            await self._lights_on()
            return
        await self.light.off()
        self._lights_out()
        await self._wait_dark()

    def lit_now(self) -> float:
        return self._lit_now()

    async def _sweep(self, during: Callable[[], Awaitable[Any]], lap: Lap, phase: str,
                     before: Callable[[], Awaitable[Any]] | None = None) -> Sweep:
        """The sweep (lapped as ``phase``), then ``before()``, then ``during()``: while the
        readings come back, where the meter leaves them in its buffer (``start_iv`` and
        ``fetch_iv``); after them otherwise."""
        start_iv = getattr(self.meter, "start_iv", None)
        buffered = (self.p.sweep_mode or getattr(self.meter, "mode", "")) == "buffered"
        if start_iv is None or not buffered:
            sweep = await run_sweep(self.meter, self.voltages, self.p.sweep_mode)
            lap(phase)
            if before is not None:
                await before()
            await during()
            return sweep
        await start_iv(self.voltages)
        lap(phase)
        if before is not None:
            await before()
        readings, _ = await asyncio.gather(self.meter.fetch_iv(), during())
        return Sweep(np.asarray(readings.voltage), np.asarray(readings.current),
                     list(readings.flags))

    async def _go_on(self, pose: Pose) -> bool:
        """Move on to the pose after ``pose`` in the plan :meth:`prepare_plan` was handed
        (its own move then finds the probe there); whether it did. A move that fails is left
        to that contact, which moves (and reports) for itself: this contact is measured and
        safe (the lift after it sees to that)."""
        plan = self._plan
        nxt = next((plan[i + 1] for i, p in enumerate(plan[:-1]) if p == pose), None)
        if nxt is None:
            return False
        try:
            await self.motion.move_to(nxt)
        except Exception as exc:  # a fault; the next contact's own move deals with it
            log.warning("moving on to the next contact failed (%s): left to it", exc)
            return False
        return True

    async def _dark(self) -> None:
        """LEDs off if they were kept on (for a re-measure that did not come): their decay
        starts now."""
        if self._lit_since is not None:
            await self.light.off()
            self._lights_out()

    async def _settle(self) -> None:
        """The contact settle, the query that follows it sent in its last ``query_lead_s``."""
        await clocks.get().sleep(max(0.0, self.p.contact_settle_s - self.p.query_lead_s))

    async def _wait_dark(self) -> None:
        """What is left of the last contact's LED decay (the next query sent just before
        its end)."""
        if hasattr(self.light, "wait_dark"):
            await self.light.wait_dark(**self._early(self.light.wait_dark))

    async def _wait_lit(self) -> None:
        """What is left of the LEDs' settle, where the board waits it apart from switching
        on (the next query sent just before its end)."""
        if hasattr(self.light, "wait_lit"):
            await self.light.wait_lit(**self._early(self.light.wait_lit))

    def _book_lead(self, wait: str, query: str) -> None:
        """Book the ``query_lead_s`` that ``query``'s phase began inside ``wait``'s (its query
        sent before the wait ended) to ``wait``, so each phase reads as it is: the wait whole,
        the query less its round trip."""
        lead = min(self.p.query_lead_s, self.timing.get(query, 0.0))
        self.timing[wait] = self.timing.get(wait, 0.0) + lead
        self.timing[query] = self.timing.get(query, 0.0) - lead

    def _early(self, wait: Any) -> dict[str, float]:
        return {"early_s": self.p.query_lead_s} if _takes(wait, "early_s") else {}

    # -- the contact check --

    async def _seat(self, contact: Contact) -> tuple[Contact, Seat]:
        """Check the contact; press a poor one further, then re-seat it, checking each time."""
        seat = Seat()
        if not self.p.contact_check:
            return contact, seat
        await self._check(seat)
        press = getattr(self.motion, "press", None)
        if seat.poor and press is not None and self.p.press_mm > 0:
            contact = await press(contact, self.p.press_mm)
            seat.pressed = True
            await self._settle()
            await self._check(seat)
        while seat.poor and seat.reseats < self.p.reseats:
            await self.meter.make_safe()  # no bias on the tips while they leave the film
            await self.motion.lift()
            seat.reseats += 1
            contact = await self.touchdown()
            if not contact.ok:
                seat.failed = contact.reason or "no contact"
                return contact, seat
            await self._settle()
            await self._check(seat)
        return contact, seat

    async def _check(self, seat: Seat) -> None:
        """One burst of readings at the check level, judged (:func:`poor_contact`)."""
        p = self.p
        burst = getattr(self.meter, "burst", None)
        if burst is not None:
            readings = await burst(self.check_level, p.check_readings, p.check_nplc)
            currents = np.asarray(readings.current)
            seat.flags = _merge(seat.flags, list(getattr(readings, "flags", [])))
        else:  # any source meter: the same level, read as a sweep
            currents = np.asarray(await self.meter.sweep([self.check_level] * p.check_readings))
        seat.checks += 1
        seat.spread = contact_spread(currents)
        seat.poor = poor_contact(currents, p.check_max_spread, p.check_noise_A)

    # -- LED drift --

    def _lit_now(self) -> float:
        """The LEDs' lit time so far, counting the current lit spell."""
        now = clocks.get().now()
        return self.lit_total_s + (now - self._lit_since if self._lit_since is not None else 0.0)

    async def _approach(self, pose: Pose) -> None:
        """Come to ``pose`` from the same side each time (-X, -Y), so that a re-measure of a
        reference lands where its first contact did, backlash and all."""
        near = Pose(pose.x - APPROACH_MM, pose.y - APPROACH_MM, pose.theta_deg)
        check = getattr(self.motion, "check_pose", None)
        if check is None or check(near):
            return  # the positioner cannot say, or the approach is out of reach: go direct
        if getattr(self.motion, "homed", True) is False:  # a fresh or re-plugged positioner
            await self.motion.home()
        await self.motion.move_to(near)

    def _remeasure_next(self) -> bool:
        """Whether the next contact starts with a re-measure of the reference."""
        return (self.p.drift_reference and self.reference is not None
                and self.since_reference + 1 >= self.p.drift_every)

    def _risen(self) -> bool:
        """The LEDs have been lit long enough for a re-measure's sweep: the board's settle
        and ``drift_settle_s`` (a contact's lit sweep that kept them on is far longer)."""
        if self._lit_since is None:
            return False
        settle = float(getattr(getattr(self.light, "p", None), "settle_s", 1.0))
        return clocks.get().now() - self._lit_since >= settle + self.p.drift_settle_s

    async def _remeasure_reference(self) -> float:
        """The slide's reference again, a short lit sweep: the LEDs' intensity now (NaN when
        the re-measure could not be made or its contact is poor)."""
        ref = self.reference
        assert ref is not None
        self.since_reference = 0
        voltages = np.linspace(self.p.v_start, self.p.v_stop, self.p.drift_points)
        try:
            await self._approach(ref.pose)
            await self.motion.move_to(ref.pose)
            contact = await self.touchdown()
            if not contact.ok:
                await self.motion.lift()
                return math.nan
            try:
                await self._settle()
                await self._wait_dark()  # nothing to wait for when the LEDs were kept on
                contact, seat = await self._seat(contact)
                if seat.poor or seat.failed or seat.flags:
                    return math.nan
                if not self._risen():
                    await self._lights_on()
                    await clocks.get().sleep(self.p.drift_settle_s)
                start = self._lit_now()
                lit = await run_sweep(self.meter, voltages, self.p.sweep_mode)
                lit_s = 0.5 * (start + self._lit_now())
            finally:
                await self._safe_contact()
                await self.motion.lift()
        except Exception as exc:  # a fault: no sample this time; the next contact recovers
            log.warning("reference re-measure on %s failed (%s): making safe", ref.film.id, exc)
            with contextlib.suppress(Exception):  # each step is tried; errors are logged
                await self.make_safe()
            return math.nan
        ok = np.isfinite(lit.current)
        if ok.sum() < 2 or lit.flags:
            return math.nan
        intensity = ref.intensity(line_fit(lit.voltage[ok], lit.current[ok])[0])
        self.drift.add(lit_s, intensity)
        return intensity / self.drift.origin  # relative to the run's start, as stored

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
        fit its surface estimate to them (it then tracks from there). A device fault during
        the map is made safe and left to the contacts: they search from the last estimate."""
        self._plan = list(poses)  # in the order they will be visited
        mapper = getattr(self.motion, "map_surface", None)
        if not self.p.height_map_points or mapper is None or not poses:
            return
        try:
            await mapper(spread_out(poses, self.p.height_map_points), OnsetSensor(self),
                         self.p.height_map_fit)
        except Exception as exc:
            log.warning("height map interrupted (%s): making safe, measuring without it", exc)
            with contextlib.suppress(Exception):  # each step is tried; errors are logged
                await self.make_safe()
        else:
            await self.meter.make_safe()

    async def _current(self) -> float:
        """One reading at the verify bias (the sweep's start, so nothing jumps after)."""
        bias = float(self.p.v_start if self.p.verify_bias_V is None else self.p.verify_bias_V)
        if hasattr(self.meter, "measure_current"):
            return float(await self.meter.measure_current(bias))
        return float(np.asarray(await self.meter.sweep([bias]))[-1])

    async def _onset_current(self) -> float:
        """One quick reading at the verify bias, for current onset: the source holds that
        level while the tips come down, so no source delay is needed (no level changes), and
        a short integration (``onset_nplc``) keeps the noise far under the floor."""
        burst = getattr(self.meter, "burst", None)
        if burst is None:
            return await self._current()
        bias = float(self.p.v_start if self.p.verify_bias_V is None else self.p.verify_bias_V)
        readings = await burst(bias, 1, self.p.onset_nplc)
        return float(np.asarray(readings.current)[0])

    async def _conducts(self) -> bool:
        """One reading at the verify bias; the source is made safe again if nothing flows."""
        if abs(await self._current()) > self.p.verify_floor_A:
            return True
        await self.meter.make_safe()  # the positioner is about to move Z
        return False

    async def _lights_on(self, settle: bool = True) -> None:
        """LEDs on and settled; ``settle`` False leaves the settle to :meth:`_wait_lit` where
        the board can wait it apart."""
        await self._switch_on(settle)
        if self._lit_since is None:
            self._lit_since = clocks.get().now()

    async def _switch_on(self, settle: bool) -> None:
        channels = self.p.channels
        apart = {} if settle or not hasattr(self.light, "wait_lit") else {"settle": False}
        if channels is None:
            if hasattr(self.light, "set_all"):
                await self.light.set_all(self.p.level, **_taken(self.light.set_all, apart))
                return
            channels = list(range(1, int(getattr(self.light, "channels", 1)) + 1))
        if hasattr(self.light, "set_many"):
            await self.light.set_many(dict.fromkeys(channels, self.p.level),
                                      **_taken(self.light.set_many, apart))
        else:
            for c in channels:
                await self.light.set(c, self.p.level)

    async def _safe_contact(self) -> None:
        """Source to 0 V and off, then LEDs off; the second runs even if the first fails."""
        try:
            await self.meter.make_safe()
        finally:
            await self.light.off()
            self._lights_out()

    def _lights_out(self) -> None:
        if self._lit_since is not None:
            self.lit_total_s += clocks.get().now() - self._lit_since
            self._lit_since = None

    def result(
        self, film: Film, index: int, pose: Pose, contact: Contact, readings: Any
    ) -> Measurement:
        r: Readings = readings
        seat = r.seat
        checked = {
            "contact_check": seat.verdict,
            "contact_pressed": seat.pressed,
            "contact_reseats": seat.reseats,
            "check_spread": seat.spread,
            "led_sample": self._sample,
        }
        self.since_reference += 1
        if r.dark is None or r.lit is None:
            reason = f"no contact: re-seat: {seat.failed}"
            return Measurement(film.id, index, pose, "failed", False, reason, checked)
        dark, lit = r.dark, r.lit
        z = r.contact.z_mm
        # What the meter said during the check counts as if it had said it in a sweep.
        flags = _merge(seat.flags, dark.flags, lit.flags, ["poor-contact"] if seat.poor else [])
        fit = photoconductance(dark.voltage, dark.current, lit.current, self.limits, flags)
        fit.flags = _merge(fit.flags)  # a poor contact the fit saw too is said once
        intensity = self.drift.at(r.lit_s) if self.p.drift_reference else 1.0
        reference = self.p.drift_reference and fit.ok and self.reference is None
        if reference:
            if not self.drift.samples:  # the run's first: its intensity is 1 by definition
                self.drift.add(r.lit_s, 1.0)
            # In the samples' terms (relative to the run's first reference), so slides chain.
            relative = self.drift.relative(r.lit_s)
            self.reference = Reference(film, pose, fit.g_dark_S, fit.g_ph_S / relative)
            self.since_reference = 0
        fields = {
            "g_ph_S": fit.g_ph_S / intensity,
            "g_dark_S": fit.g_dark_S,
            "r2": fit.r2,
            "residual_A": fit.residual_A,
            "flags": ",".join(fit.flags),
            "contact_z_mm": float("nan") if z is None else float(z),
            **checked,
            "g_ph_raw_S": fit.g_ph_S,
            "led_intensity": intensity,
            "led_reference": reference,
        }
        arrays = {"voltage": dark.voltage, "i_dark": dark.current, "i_light": lit.current}
        if r.sweep is not None:
            fields.update(_sweep_fields(r.sweep))
            if r.sweep.adaptive is not None:
                arrays.update(zip(("adaptive_voltage", "adaptive_i_dark", "adaptive_i_light"),
                                  r.sweep.adaptive, strict=True))
        status = "measured" if fit.ok else "flagged"
        reason = "" if fit.ok else "flagged: " + ", ".join(fit.flags)
        return Measurement(film.id, index, pose, status, fit.ok, reason, fields, arrays)

    # -- the run's summary --

    @staticmethod
    def summarize(rows: Iterable[Mapping[str, Any]]) -> dict[str, Any]:
        """``summary.json``'s contact-check counts and LED drift, from the stored rows."""
        checked = pressed = reseated = poor = samples = 0
        intensity: list[float] = []
        for row in rows:
            f = row.get("fields") or {}
            if f.get("contact_check"):
                checked += 1
                pressed += bool(f.get("contact_pressed"))
                reseated += bool(f.get("contact_reseats"))
                poor += f["contact_check"] == "poor"
            if _finite(f.get("led_sample")):
                samples += 1
            if _finite(f.get("led_intensity")):
                intensity.append(float(f["led_intensity"]))
        low = min(intensity, default=1.0)
        return {
            "contacts_checked": checked,
            "pressed": pressed,
            "reseated": reseated,
            "poor_contacts_left": poor,
            "led_drift": {
                "reference_samples": samples,
                "intensity_last": round(intensity[-1], 6) if intensity else None,
                "intensity_min": round(low, 6),
                "beyond_2pct": bool(1.0 - low > DRIFT_FLAG),
            },
        }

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
        current = abs(await self.probe._onset_current())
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


async def _nothing() -> None:
    return None


def _sweep_fields(record: SweepRecord) -> dict[str, Any]:
    return {"sweep_points": record.points, "sweep_taken": record.taken,
            "sweep_fell_back": record.fell_back, "sweep_reason": record.reason,
            "g_ph_ci_rel": record.ci_rel}


def _finite(value: Any) -> bool:
    return isinstance(value, int | float) and math.isfinite(value)


def _takes(fn: Any, name: str) -> bool:
    try:
        return name in inspect.signature(fn).parameters
    except (TypeError, ValueError):
        return False


def _taken(fn: Any, kwargs: dict[str, Any]) -> dict[str, Any]:
    """Those of ``kwargs`` that ``fn`` takes."""
    return {k: v for k, v in kwargs.items() if _takes(fn, k)}


def _merge(*lists: Sequence[str]) -> list[str]:
    out: list[str] = []
    for flags in lists:
        out += [f for f in flags if f not in out]
    return out
