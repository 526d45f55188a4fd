"""Faults on request: the ``faults`` section of the simulator config, and the plan that fires them.

Two ways to ask for a fault, freely mixed:

* **scheduled events**, each triggered ``at_s`` simulated seconds after the lab opened, or by
  the ``on_command``-th line (serial) or message (SCPI) the device receives;
* **rates**: a probability per opportunity (per line received, per query, per reading
  message, per LED switch-on), drawn from the faults' own seeded random stream.

An armed event waits for its first opportunity: a byte fault for the next line, a timeout for
the next query. Hangs and disconnects need none and fire at once. Every fault that fires is
recorded in the truth log as ``{"kind": "fault", "device", "fault", "t_sim", ...}``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Literal, get_args

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, model_validator

from labflow import clock

Device = Literal["marlin", "keithley", "leds", "profilometer"]
Kind = Literal["corrupt", "drop", "hang", "disconnect", "timeout", "compliance", "led_fail"]

SERIAL_DEVICES = ("marlin", "leds", "profilometer")
#: The faults each device can suffer.
KINDS: dict[str, tuple[str, ...]] = {
    "marlin": ("corrupt", "drop", "hang", "disconnect"),
    "leds": ("corrupt", "drop", "hang", "disconnect", "led_fail"),
    "profilometer": ("corrupt", "drop", "hang", "disconnect"),
    "keithley": ("timeout", "compliance"),
}
#: Faults that act as soon as they are armed; the others wait for an opportunity.
IMMEDIATE = ("hang", "disconnect")
DEFAULT_DISCONNECT_S = 1.0


class FaultEvent(BaseModel):
    """One scheduled fault."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    device: Device
    kind: Kind
    at_s: float | None = Field(None, ge=0, description="simulated seconds after the lab opened")
    on_command: int | None = Field(None, ge=1, description="the device's Nth line or message")
    duration_s: float | None = Field(
        None, gt=0, description="hang: how long (default: for ever); disconnect: before the "
        "port returns (default 1 s)")
    direction: Literal["to_device", "from_device"] = Field(
        "to_device", description="corrupt/drop: bytes the host sends, or bytes it receives")
    channel: int | None = Field(None, ge=1, description="led_fail: the LED (default: any)")
    count: int = Field(1, ge=1, description="led_fail: how many switch-ons fail")

    @model_validator(mode="after")
    def _check(self) -> FaultEvent:
        if (self.at_s is None) == (self.on_command is None):
            raise ValueError("a fault event needs exactly one of at_s or on_command")
        if self.kind not in KINDS[self.device]:
            raise ValueError(f"{self.device} cannot have a '{self.kind}' fault "
                             f"(it can have: {', '.join(KINDS[self.device])})")
        return self


class FaultRates(BaseModel):
    """Probabilities per opportunity for one device."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    corrupt: float = Field(0.0, ge=0, le=1, description="per line: one byte changed")
    drop: float = Field(0.0, ge=0, le=1, description="per line: one byte lost")
    direction: Literal["to_device", "from_device"] = "to_device"
    hang: float = Field(0.0, ge=0, le=1, description="per line: the device stops answering")
    disconnect: float = Field(0.0, ge=0, le=1, description="per line: the USB link drops")
    duration_s: float = Field(2.0, gt=0, description="of a random hang or disconnect")
    timeout: float = Field(0.0, ge=0, le=1, description="per query: no answer")
    compliance: float = Field(0.0, ge=0, le=1, description="per reading message: a short")
    led_fail: float = Field(0.0, ge=0, le=1, description="per switch-on: the LED stays dark")


class FaultsConfig(BaseModel):
    """The ``faults`` section: ``seed``, per-device ``rates`` and scheduled ``events``."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    seed: int | None = Field(None, description="random stream of the rates (default: slide seed)")
    rates: dict[Device, FaultRates] = Field(default_factory=dict)
    events: list[FaultEvent] = Field(default_factory=list)

    @model_validator(mode="after")
    def _rates_fit(self) -> FaultsConfig:
        for device, rates in self.rates.items():
            for kind in get_args(Kind):
                if getattr(rates, kind) > 0 and kind not in KINDS[device]:
                    raise ValueError(f"rates.{device}: {device} cannot have '{kind}' faults")
        return self


@dataclass
class Fault:
    """A fault that fired: what the device must do, with the event's details."""

    device: str
    kind: str
    duration_s: float | None = None
    direction: str = "to_device"
    channel: int | None = None
    count: int = 1
    source: str = "event"  # "event" or "rate"


class FaultPlan:
    """Arms the configured faults and hands them to the devices at their opportunities.

    A device calls :meth:`count` for each line or message it receives, then :meth:`take` at
    each opportunity of a kind; immediate faults scheduled by time reach the device through
    the handler it registered with :meth:`on_immediate`.
    """

    def __init__(self, config: FaultsConfig, log: Any, seed: int) -> None:
        self.config = config
        self.log = log
        self.rng = np.random.default_rng([config.seed if config.seed is not None else seed,
                                          0xFA017])
        self._pending = list(config.events)
        self._armed: list[FaultEvent] = []
        self._counts: dict[str, int] = {}
        self._handlers: dict[str, Any] = {}
        self._t0 = 0.0
        self._timers: list[Any] = []

    # -- life cycle --

    def start(self) -> None:
        """Start counting time from now; schedule the time-triggered immediate faults."""
        import asyncio

        loop = asyncio.get_running_loop()
        self._t0 = loop.time()
        for event in self.config.events:
            if event.at_s is not None:
                self._timers.append(loop.call_at(self._t0 + event.at_s, self._arm, event))

    def stop(self) -> None:
        for timer in self._timers:
            timer.cancel()
        self._timers.clear()

    def on_immediate(self, device: str, handler: Any) -> None:
        """``handler(fault)`` runs when a hang or disconnect of ``device`` fires."""
        self._handlers[device] = handler

    # -- opportunities --

    def count(self, device: str) -> int:
        """One more line or message for ``device``; arms count-triggered events. Returns it."""
        n = self._counts[device] = self._counts.get(device, 0) + 1
        for event in [e for e in self._pending if e.device == device and e.on_command == n]:
            self._arm(event)
        return n

    def take(self, device: str, kind: str, channel: int | None = None) -> Fault | None:
        """The fault of ``kind`` that hits this opportunity, if any (armed first, then rate)."""
        for event in self._armed:
            if event.device == device and event.kind == kind and (
                    channel is None or event.channel in (None, channel)):
                self._armed.remove(event)
                return _fault(event)
        rates = self.config.rates.get(device)  # type: ignore[call-overload]
        p = getattr(rates, kind, 0.0) if rates is not None else 0.0
        if p > 0 and self.rng.random() < p:
            duration = rates.duration_s if kind in IMMEDIATE else None
            return Fault(device, kind, duration, rates.direction, channel, 1, "rate")
        return None

    def uniform(self) -> float:
        """A draw from the faults' stream (which byte, which bit)."""
        return float(self.rng.random())

    def record(self, fault: Fault, **detail: Any) -> None:
        """Log a fault that acted, with what it did."""
        extra = {"duration_s": fault.duration_s} if fault.kind in IMMEDIATE else {}
        if fault.kind in ("corrupt", "drop"):
            extra["direction"] = fault.direction
        if fault.channel is not None:
            extra["channel"] = fault.channel
        self.log.record("fault", clock.get().now(), device=fault.device, fault=fault.kind,
                        source=fault.source, **extra, **detail)

    # -- arming --

    def _arm(self, event: FaultEvent) -> None:
        if event not in self._pending:
            return
        self._pending.remove(event)
        if event.kind in IMMEDIATE:
            handler = self._handlers.get(event.device)
            if handler is not None:
                handler(_fault(event))
            return
        self._armed.append(event)


def _fault(event: FaultEvent) -> Fault:
    duration = event.duration_s
    if event.kind == "disconnect" and duration is None:
        duration = DEFAULT_DISCONNECT_S
    return Fault(event.device, event.kind, duration, event.direction, event.channel, event.count)


def forever(duration_s: float | None) -> float:
    """A hang's length in seconds: ``inf`` when none was given."""
    return math.inf if duration_s is None else duration_s
