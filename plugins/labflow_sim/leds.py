"""The LED relay board (an Arduino driving solid-state relays) on a pseudo-terminal.

Protocol: ASCII lines ending in ``\\n`` (``\\r\\n`` accepted), case-insensitive, at most 63
characters; one answer line per command::

    ID?                  -> ID LABFLOW-LEDS 1.0 CHANNELS 4
    ON <ch|ALL>          -> OK
    OFF <ch|ALL>         -> OK
    LEVEL <ch|ALL> <n>   -> OK            n = 0..255, the PWM duty used while on (boot: 255)
    STATE?               -> STATE 1:ON:255 2:OFF:255 3:OFF:255 4:OFF:255
    anything else        -> ERR 1 UNKNOWN COMMAND | ERR 2 BAD CHANNEL | ERR 3 BAD LEVEL
                            | ERR 4 LINE TOO LONG

At boot (power-up, or after a USB reconnect resets the board) every channel is off and the
board prints ``READY LABFLOW-LEDS 1.0``. With ``boot_s`` set, the boot takes that long in the
lab's (simulated) time, as an Uno's bootloader does: lines sent meanwhile are lost, and READY
comes at its end. The pty cannot see a port being opened, so the boot runs when the lab opens
and at each replug, which is when a driver that opens at once meets it.

The light on the sample follows the switched state with a first-order lag of ``tau_s``
(rising and decaying alike); :class:`Illumination` gives its value at any instant, which the
source meter's photocurrent follows. LEDs age while lit: each channel loses
``loss_pct_per_h`` of its intensity per hour it has been lit (:meth:`LedBoard.intensity`).
"""

from __future__ import annotations

import asyncio
import contextlib
import math
from typing import Any

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, model_validator

from labflow import clock
from labflow_sim.faults import FaultPlan
from labflow_sim.wire import LineDevice

MAX_LINE = 63


class LedConfig(BaseModel):
    """The ``leds`` section of the simulator config."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    channels: int = Field(4, ge=1, le=16)
    # 0.2 s: the timing model's 1.0 s LED on-settle and off-decay are five time constants.
    tau_s: float = Field(0.2, gt=0, description="time constant of the light's rise and decay")
    weights: list[float] | None = Field(
        None, description="each channel's share of full illumination (default: equal)")
    boot_s: float = Field(0.0, ge=0, description="bootloader time at power-up and after a "
                          "replug, deaf to the line, before READY (an Uno: up to about 3 s; "
                          "inf: a board that never starts its sketch)")

    @model_validator(mode="after")
    def _weights_fit(self) -> LedConfig:
        if self.weights is not None and (len(self.weights) != self.channels
                                         or any(w < 0 for w in self.weights)):
            raise ValueError(f"weights must be {self.channels} numbers >= 0")
        return self


class Illumination:
    """L(t) in [0, 1]: relaxes exponentially toward its target, with time constant tau."""

    def __init__(self, tau_s: float) -> None:
        self.tau_s = tau_s
        self._from, self._target, self._t0 = 0.0, 0.0, 0.0

    def at(self, t: float) -> float:
        dt = max(0.0, t - self._t0)
        return self._target + (self._from - self._target) * math.exp(-dt / self.tau_s)

    def aim(self, target: float, t: float) -> None:
        self._from, self._target, self._t0 = self.at(t), target, t

    @property
    def target(self) -> float:
        return self._target


class LedBoard(LineDevice):
    """The board's firmware: switch state, levels, and which LEDs actually light."""

    def __init__(self, config: LedConfig, write: Any, plan: FaultPlan, log: Any,
                 loss_pct_per_h: float = 0.0) -> None:
        super().__init__(write)
        self.loss_pct_per_h = loss_pct_per_h
        self._lit_s = [0.0] * config.channels  # hours of life used, in seconds lit
        self._lit_since: list[float | None] = [None] * config.channels
        self._last_lit = list(range(config.channels))
        self.config = config
        self.plan = plan
        self.log = log
        n = config.channels
        self.weights = config.weights or [1.0 / n] * n
        self.light = Illumination(config.tau_s)
        self._failing: dict[int, tuple[Any, int]] = {}  # channel -> (fault, switch-ons left)
        self._logged: tuple | None = None
        self._booting: asyncio.Task | None = None
        self._boot_state()

    def _boot_state(self) -> None:
        n = self.config.channels
        self.on = [False] * n
        self.lit = [False] * n
        self.level = [255] * n

    def start(self) -> None:
        """Power-up or a replug: the bootloader for ``boot_s``, then the sketch says READY."""
        if self.config.boot_s:
            self._booting = asyncio.create_task(self._boot())
            return
        self.start_serving()
        self.write("READY LABFLOW-LEDS 1.0")

    async def _boot(self) -> None:
        # The bootloader waits for an upload that never comes, then starts the sketch: a
        # timeout, not work, so on a simulated clock the host's own timeouts run meanwhile.
        never = asyncio.Event()
        if math.isinf(self.config.boot_s):
            await never.wait()  # stuck in the bootloader for good
        with contextlib.suppress(TimeoutError):
            async with clock.get().timeout(self.config.boot_s):
                await never.wait()
        self._booting = None
        self._lines.clear()  # what the host sent to the bootloader never reaches the sketch
        self.start_serving()
        self.write("READY LABFLOW-LEDS 1.0")

    def stop_serving(self) -> None:
        if self._booting is not None:
            self._booting.cancel()
            self._booting = None
        super().stop_serving()

    def unplugged(self) -> None:
        """The USB cable came out: the board resets and every relay opens."""
        self.stop_serving()
        self._boot_state()
        self._update()

    def illumination(self, t: float) -> float:
        light = self.light.at(t)
        return light * self.intensity(t) if self.loss_pct_per_h else light

    def lit_s(self, ch: int, t: float) -> float:
        """Seconds channel ``ch`` (0-based) has been lit by loop time ``t``."""
        since = self._lit_since[ch]
        return self._lit_s[ch] + (max(0.0, t - since) if since is not None else 0.0)

    def intensity(self, t: float) -> float:
        """The LEDs' intensity relative to new at loop time ``t``: the mean of the channels
        lit now (or last lit; all before any was), weighted as they light the sample."""
        chans = [ch for ch in range(self.config.channels) if self.lit[ch]] or self._last_lit
        w = [self.weights[ch] for ch in chans]
        left = [max(0.0, 1.0 - self.loss_pct_per_h / 100 * self.lit_s(ch, t) / 3600)
                for ch in chans]
        return float(np.average(left, weights=w)) if sum(w) > 0 else 1.0

    async def handle(self, text: str) -> None:
        self.write(self._answer(text))

    def _answer(self, text: str) -> str:
        if len(text) > MAX_LINE:
            return "ERR 4 LINE TOO LONG"
        words = text.strip().upper().split()
        if words == ["ID?"]:
            return f"ID LABFLOW-LEDS 1.0 CHANNELS {self.config.channels}"
        if words == ["STATE?"]:
            return "STATE " + " ".join(
                f"{i + 1}:{'ON' if on else 'OFF'}:{lv}"
                for i, (on, lv) in enumerate(zip(self.on, self.level, strict=True)))
        if not words or words[0] not in ("ON", "OFF", "LEVEL") or len(words) != (
                3 if words[0] == "LEVEL" else 2):
            return "ERR 1 UNKNOWN COMMAND"
        channels = self._channels(words[1])
        if channels is None:
            return "ERR 2 BAD CHANNEL"
        if words[0] == "LEVEL":
            if not words[2].isdigit() or not 0 <= int(words[2]) <= 255:
                return "ERR 3 BAD LEVEL"
            for ch in channels:
                self.level[ch] = int(words[2])
        else:
            for ch in channels:
                self._switch(ch, words[0] == "ON")
        self._update()
        return "OK"

    def _channels(self, word: str) -> list[int] | None:
        if word == "ALL":
            return list(range(self.config.channels))
        if word.isdigit() and 1 <= int(word) <= self.config.channels:
            return [int(word) - 1]
        return None

    def _switch(self, ch: int, on: bool) -> None:
        self.on[ch] = on
        if not on or self.lit[ch]:
            self.lit[ch] = on
            return
        fault, left = self._failing.pop(ch, (None, 0))
        if not left:
            fault = self.plan.take("leds", "led_fail", channel=ch + 1)
            left = fault.count if fault else 0
        if fault is not None and left:
            fault.channel = ch + 1
            self.plan.record(fault)
            if left > 1:
                self._failing[ch] = (fault, left - 1)
            return  # the relay clicks; the LED stays dark
        self.lit[ch] = True

    def _age(self, t: float) -> None:
        """Bring each channel's lit time up to ``t`` and start or stop its count."""
        if any(self.lit):
            self._last_lit = [ch for ch, lit in enumerate(self.lit) if lit]
        for ch, lit in enumerate(self.lit):
            since = self._lit_since[ch]
            if since is not None:
                self._lit_s[ch] += max(0.0, t - since)
            self._lit_since[ch] = t if lit else None

    def _update(self) -> None:
        """Aim the light at the lit channels' total, and log what changed."""
        self._age(asyncio.get_running_loop().time())
        target = sum(w * lv / 255.0 for w, lv, lit in zip(
            self.weights, self.level, self.lit, strict=True) if lit)
        if target != self.light.target:
            self.light.aim(target, asyncio.get_running_loop().time())
        state = (tuple(self.on), tuple(self.lit), target)
        if state != self._logged:
            self._logged = state
            self.log.record("leds", clock.get().now(), on=list(self.on), lit=list(self.lit),
                            level=list(self.level), target=target)
