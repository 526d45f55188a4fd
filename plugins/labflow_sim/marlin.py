"""A Marlin 2.x-like motion controller on a pseudo-terminal, driving the simulated gantry.

What it reproduces (docs/simulator.md lists it all):

* the host protocol: ``N<n> <command>*<checksum>`` lines; a bad checksum, a missing checksum
  or a skipped line number answers ``Error:<reason>, Last Line: <n>``, then ``Resend: <n+1>``
  and ``ok``, after discarding whatever else was waiting in the receive buffer;
* one ``ok`` per command, sent once the command is done: a move is done when it is in the
  planner queue, so a full queue delays the ``ok``; blocking commands (M400, G28, G4, a move
  waiting for queue space) print ``echo:busy: processing`` every ``keepalive_s``;
* an emergency parser: M112 (kill), M410 (quick stop) and M108 act the moment they arrive;
* the yaw axis is **A**, a rotational axis in degrees (E is left to extruders);
* NO_MOTION_BEFORE_HOMING: after boot, M84 or a kill, moves answer ``echo:Home XYZA First``;
  soft endstops clamp targets (as Marlin does), M211 switches them.
"""

from __future__ import annotations

import asyncio
import contextlib
import re
from collections import deque
from collections.abc import AsyncIterator, Callable
from functools import reduce

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, model_validator

from labflow import clock
from labflow.kinematics import AxisLimits, MotionModel
from labflow_sim.gantry import AXES, Block, Gantry, axis_block, plan_block
from labflow_sim.wire import LineDevice

Vec4 = tuple[float, float, float, float]
FIRMWARE = "Marlin 2.1.2.1"
_WORD = re.compile(r"([A-Z])\s*([-+]?(?:\d+\.?\d*|\.\d+))?")
_CODE = re.compile(r"([GM])(\d+)")
_INT = re.compile(r"\s*[-+]?\d+")


class Axis(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)

    speed: float = Field(gt=0, description="max feedrate, units/s (M203)")
    accel: float = Field(gt=0, description="max acceleration, units/s^2 (M201)")


class MarlinConfig(BaseModel):
    """The ``marlin`` section of the simulator config."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    xy: Axis = Axis(speed=100.0, accel=500.0)
    z: Axis = Axis(speed=10.0, accel=100.0)
    yaw: Axis = Axis(speed=90.0, accel=360.0)
    steps_per_unit: Vec4 = (80.0, 80.0, 400.0, 100.0)
    soft_min: Vec4 = Field((0.0, 0.0, 0.0, 0.0), description="soft endstops, X Y Z A")
    soft_max: Vec4 = (150.0, 120.0, 30.0, 45.0)
    home: Vec4 = Field((0.0, 0.0, 30.0, 0.0), description="where each axis's endstop is")
    homing_speed: Vec4 = (50.0, 50.0, 8.0, 45.0)
    homing_bump: Vec4 = (5.0, 5.0, 2.0, 5.0)
    planner_blocks: int = Field(4, ge=1, le=64)
    keepalive_s: float = Field(2.0, gt=0)
    feedrate_mm_min: float = Field(1500.0, gt=0, description="feedrate at boot, before any F")
    require_homing: bool = True
    damage_overtravel_mm: float = Field(0.5, gt=0)
    bed_z_mm: float = Field(0.0, description="what the tips hit off the glass")

    @model_validator(mode="after")
    def _home_in_travel(self) -> MarlinConfig:
        for i, axis in enumerate(AXES):
            if not self.soft_min[i] < self.soft_max[i]:
                raise ValueError(f"soft_min must be below soft_max on {axis}")
            if self.home[i] not in (self.soft_min[i], self.soft_max[i]):
                raise ValueError(f"home of {axis} must be one of its travel limits")
        return self

    def motion(self) -> MotionModel:
        return MotionModel(*(AxisLimits(a.speed, a.accel) for a in (self.xy, self.z, self.yaw)))


def checksum(text: str) -> int:
    """Marlin's line checksum: XOR of every byte before the ``*``."""
    return reduce(lambda c, b: c ^ b, text.encode("latin-1"), 0)


def numbered(n: int, command: str) -> str:
    """A host's line for ``command``: ``N<n> <command>*<checksum>``."""
    body = f"N{n} {command}"
    return f"{body}*{checksum(body)}"


def _strtol(text: str) -> int:
    m = _INT.match(text)
    return int(m.group()) if m else 0


class MarlinSim(LineDevice):
    """The firmware: host protocol, G-code, planner queue; the gantry does the moving."""

    def __init__(self, config: MarlinConfig, gantry: Gantry, write: Callable[[str], None],
                 flush_input: Callable[[], None]) -> None:
        super().__init__(write)
        self.config = config
        self.gantry = gantry
        self.flush_input = flush_input
        self.model = config.motion()
        self.queue: deque[Block] = deque()
        self._changed = Signal()
        self._executor: asyncio.Task | None = None
        self._busy_now = False
        self.killed = False
        self.gantry.pos = np.array(config.home, float)
        self._boot_state()

    # -- life cycle --

    def _boot_state(self) -> None:
        cfg = self.config
        self.last_n = 0
        self.absolute = True
        self.feed = cfg.feedrate_mm_min / 60.0
        self.keepalive_s = cfg.keepalive_s
        self.soft_endstops = True
        self.homed = [False] * 4
        self.shift = np.zeros(4)  # G92: logical = native + shift
        # The firmware believes it is at 0 wherever it woke up: native = physical + err.
        self.err = -self.gantry.position()
        self.position = np.zeros(4)  # logical, where the last queued move ends
        self.queue.clear()
        self._lines.clear()
        self._busy_now = False

    def start(self, banner: bool = True) -> None:
        """Run the firmware on the current loop (boot, or reboot after a reset)."""
        self.killed = False
        self.start_serving()
        self._executor = asyncio.create_task(self._execute())
        if banner:
            self.write("start")
            self.write(f"echo:{FIRMWARE} (labflow simulator)")

    def halt(self) -> None:
        """Stop every task: the head stops where it is (the tasks' cancellation freezes it)."""
        self.stop_serving()
        if self._executor is not None:
            self._executor.cancel()
            self._executor = None
        self.queue.clear()

    def reset(self) -> None:
        """The reset button: reboot, position lost."""
        self.halt()
        self._after_stop(self.boot)

    def boot(self) -> None:
        """Power-up (or the reset a reconnect causes): unhomed, lines from 0, banner."""
        self._boot_state()
        self.start()

    def _after_stop(self, then: Callable[[], None]) -> None:
        # The cancelled move freezes the head on the loop's next turn; act after it.
        asyncio.get_running_loop().call_soon(then)

    # -- the receive side --

    def on_line(self, raw: bytes) -> None:
        """A line from the host (the port strips the terminator)."""
        if self.killed:
            return
        text = raw.decode("latin-1")
        code = _emergency_code(text)
        if code == "M112":
            self.kill()
            return
        if code == "M410":
            self.quick_stop()
        super().on_line(raw)

    def kill(self) -> None:
        """M112: stop dead and halt; nothing answers until a reset or a reconnect."""
        self.halt()
        self.killed = True
        self.homed = [False] * 4
        self.write("Error:Printer halted. kill() called!")

    def quick_stop(self) -> None:
        """M410: drop every planned move and stop the steppers where they are."""
        if self._executor is not None:
            self._executor.cancel()
        self.queue.clear()

        def resume() -> None:
            self.position = self.gantry.position() + self.err + self.shift
            self._executor = asyncio.create_task(self._execute())
            self._changed.fire()

        self._after_stop(resume)

    async def handle(self, text: str) -> None:
        line = text.split(";", 1)[0].strip()
        if not line:
            return
        if line.startswith("N"):
            npos = 0
            if "M110" in line:
                n2 = line.find("N", 4)
                npos = n2 if n2 >= 0 else 0
            number = _strtol(line[npos + 1:])
            if number != self.last_n + 1 and "M110" not in line:
                return self._line_error("Line Number is not Last Line Number+1")
            star = line.rfind("*")
            if star < 0:
                return self._line_error("No Checksum with line number")
            if _strtol(line[star + 1:]) != checksum(line[:star]):
                return self._line_error("checksum mismatch")
            self.last_n = number
            line = re.sub(r"^N[-+]?\d*\s*", "", line[:star]).strip()
        else:
            line = line.split("*", 1)[0].strip()
        await self._command(line)
        self.write("ok")

    def _line_error(self, reason: str) -> None:
        self.write(f"Error:{reason}, Last Line: {self.last_n}")
        self._lines.clear()  # Marlin empties its receive buffer before asking to resend
        self.flush_input()
        self.write(f"Resend: {self.last_n + 1}")
        self.write("ok")

    # -- G-code --

    async def _command(self, line: str) -> None:
        m = _CODE.match(line)
        handler = getattr(self, f"_{m.group(1)}{int(m.group(2))}", None) if m else None
        if handler is None:
            self.write(f'echo:Unknown command: "{line}"')
            return
        words = {k: (float(v) if v else None) for k, v in _WORD.findall(line[m.end():])}
        await handler(words)

    async def _G0(self, words: dict) -> None:
        axes = [i for i, a in enumerate(AXES) if a in words and words[a] is not None]
        if self.config.require_homing and any(not self.homed[i] for i in axes):
            missing = "".join(AXES[i] for i in axes if not self.homed[i])
            self.write(f"echo:Home {missing} First")
            return
        if words.get("F"):
            self.feed = words["F"] / 60.0
        target = self.position.copy()
        for i in axes:
            target[i] = target[i] + words[AXES[i]] if not self.absolute else words[AXES[i]]
        native = target - self.shift
        if self.soft_endstops:
            lo, hi = np.array(self.config.soft_min), np.array(self.config.soft_max)
            for i in range(4):
                if self.homed[i]:
                    native[i] = min(max(native[i], lo[i]), hi[i])
        self.position = native + self.shift
        await self._plan(plan_block(self._queue_end(), self._reachable(native), self.feed,
                                    self.model))

    def _reachable(self, native: np.ndarray) -> np.ndarray:
        """The physical target of a move; past the mechanical travel the carriage stalls
        against the frame (steps are lost, and the truth log says so)."""
        target = native - self.err
        lo, hi = np.array(self.config.soft_min), np.array(self.config.soft_max)
        stalled = np.clip(target, lo, hi)
        if np.any(stalled != target):
            self.err += target - stalled
            self.gantry.log.record("crash", clock.get().now(), target=target.tolist(),
                                   stopped_at=stalled.tolist())
        return stalled

    _G1 = _G0

    async def _G4(self, words: dict) -> None:
        await self._synchronize()
        seconds = (words.get("P") or 0.0) / 1000.0 + (words.get("S") or 0.0)
        async with self._busy():
            await asyncio.sleep(seconds)

    async def _G28(self, words: dict) -> None:
        asked = [i for i, a in enumerate(AXES) if a in words]
        order = [i for i in (2, 0, 1, 3) if not asked or i in asked]  # Z up first
        await self._synchronize()
        cfg = self.config
        async with self._busy():
            for i in order:
                home = cfg.home[i]
                toward = 1.0 if home == cfg.soft_max[i] else -1.0
                fast = AxisLimits(cfg.homing_speed[i], self.model_accel(i))
                slow = AxisLimits(cfg.homing_speed[i] / 2, self.model_accel(i))
                bump = home - toward * cfg.homing_bump[i]
                for target, limits in ((home, fast), (bump, fast), (home, slow)):
                    await self._plan(axis_block(self._queue_end(), i, target, limits))
                await self._drain()
                self.homed[i] = True
                self.err[i] = 0.0
                self.shift[i] = 0.0
                self.position[i] = home

    def model_accel(self, i: int) -> float:
        return (self.model.xy, self.model.xy, self.model.z, self.model.yaw)[i].accel

    async def _G90(self, words: dict) -> None:
        self.absolute = True

    async def _G91(self, words: dict) -> None:
        self.absolute = False

    async def _G92(self, words: dict) -> None:
        for i, a in enumerate(AXES):
            if words.get(a) is not None:
                native = self.position[i] - self.shift[i]
                self.shift[i] = words[a] - native
                self.position[i] = words[a]

    async def _M17(self, words: dict) -> None:
        return None

    async def _M84(self, words: dict) -> None:
        await self._synchronize()
        asked = [i for i, a in enumerate(AXES) if a in words] or range(4)
        for i in asked:
            self.homed[i] = False  # a free axis may be pushed: its position is not trusted

    _M18 = _M84

    async def _M108(self, words: dict) -> None:
        return None  # the emergency parser acted on it already

    _M410 = _M108

    async def _M110(self, words: dict) -> None:
        if words.get("N") is not None:
            self.last_n = int(words["N"])

    async def _M113(self, words: dict) -> None:
        if words.get("S") is not None:
            self.keepalive_s = words["S"]
        else:
            self.write(f"echo:M113 S{self.keepalive_s:g}")

    async def _M114(self, words: dict) -> None:
        live = self.gantry.position() + self.err
        if "R" in words:
            self.write(_xyza(live + self.shift))
            return
        steps = np.array(self.config.steps_per_unit)
        counts = " ".join(f"{a}:{int(round(c))}" for a, c in zip(AXES, live * steps, strict=True))
        self.write(f"{_xyza(self.position)} Count {counts}")

    async def _M115(self, words: dict) -> None:
        self.write(f"FIRMWARE_NAME:{FIRMWARE} (labflow simulator) "
                   "SOURCE_CODE_URL:github.com/MarlinFirmware/Marlin PROTOCOL_VERSION:1.0 "
                   "MACHINE_TYPE:labflow probe robot EXTRUDER_COUNT:0 AXIS_COUNT:4 "
                   "UUID:6c0a1f9e-5b1d-4c2a-9e0e-1ab5f1ab5f10")
        for cap, on in (("SERIAL_XON_XOFF", 0), ("EEPROM", 0), ("AUTOREPORT_POS", 0),
                        ("AUTOREPORT_TEMP", 0), ("EMERGENCY_PARSER", 1), ("ARCS", 0),
                        ("SDCARD", 0), ("HOST_ACTION_COMMANDS", 0)):
            self.write(f"Cap:{cap}:{on}")

    async def _M119(self, words: dict) -> None:
        self.write("Reporting endstop status")
        live = self.gantry.position()
        for i, a in enumerate(AXES):
            side = "max" if self.config.home[i] == self.config.soft_max[i] else "min"
            hit = abs(live[i] - self.config.home[i]) < 1e-6
            self.write(f"{a.lower()}_{side}: {'TRIGGERED' if hit else 'open'}")

    async def _M201(self, words: dict) -> None:
        self._set_limits(words, "accel")

    async def _M203(self, words: dict) -> None:
        self._set_limits(words, "speed")

    def _set_limits(self, words: dict, what: str) -> None:
        m = self.model
        groups = {"xy": m.xy, "z": m.z, "yaw": m.yaw}
        for letter, group in (("X", "xy"), ("Y", "xy"), ("Z", "z"), ("A", "yaw")):
            value = words.get(letter)
            if value is not None and value > 0:
                old = groups[group]
                groups[group] = AxisLimits(value if what == "speed" else old.speed,
                                           value if what == "accel" else old.accel)
        self.model = MotionModel(groups["xy"], groups["z"], groups["yaw"])

    async def _M211(self, words: dict) -> None:
        if words.get("S") is not None:
            self.soft_endstops = bool(words["S"])
        lo = " ".join(f"{a}{v:.2f}" for a, v in zip(AXES, self.config.soft_min, strict=True))
        hi = " ".join(f"{a}{v:.2f}" for a, v in zip(AXES, self.config.soft_max, strict=True))
        state = "ON" if self.soft_endstops else "OFF"
        self.write(f"echo:Soft endstops: {state}  Min:  {lo}  Max:  {hi}")

    async def _M400(self, words: dict) -> None:
        await self._synchronize()

    async def _M503(self, words: dict) -> None:
        m, steps = self.model, self.config.steps_per_unit
        for text in (
            "; Linear Units:", "  G21 ; (mm)",
            "; Steps per unit:",
            "  M92 " + " ".join(f"{a}{v:.2f}" for a, v in zip(AXES, steps, strict=True)),
            "; Max feedrates (units/s):",
            f"  M203 X{m.xy.speed:.2f} Y{m.xy.speed:.2f} Z{m.z.speed:.2f} A{m.yaw.speed:.2f}",
            "; Max Acceleration (units/s2):",
            f"  M201 X{m.xy.accel:.2f} Y{m.xy.accel:.2f} Z{m.z.accel:.2f} A{m.yaw.accel:.2f}",
            "; Home offset:", "  M206 X0.00 Y0.00 Z0.00 A0.00",
            "; Soft endstops:",
            f"  M211 S{int(self.soft_endstops)} ; {'ON' if self.soft_endstops else 'OFF'}",
        ):
            self.write("echo:" + text)

    async def _M999(self, words: dict) -> None:
        return None  # only a "stopped" machine needs it, and this one never stops itself

    # -- the planner --

    def _queue_end(self) -> np.ndarray:
        """Physical position at the end of the last planned move."""
        return self.queue[-1].end.copy() if self.queue else self.gantry.position()

    async def _plan(self, block: Block) -> None:
        if block.duration <= 0:
            return
        if len(self.queue) >= self.config.planner_blocks:
            async with self._busy():
                await self._changed.wait_for(
                    lambda: len(self.queue) < self.config.planner_blocks)
        self.queue.append(block)
        self._changed.fire()

    async def _drain(self) -> None:
        await self._changed.wait_for(lambda: not self.queue and not self.gantry.moving)

    async def _synchronize(self) -> None:
        """Wait until every planned move is done, keeping the host informed."""
        if self.queue or self.gantry.moving:
            async with self._busy():
                await self._drain()

    async def _execute(self) -> None:
        while True:
            await self._changed.wait_for(lambda: bool(self.queue))
            await self.gantry.run(self.queue[0])
            self.queue.popleft()
            self._changed.fire()

    @contextlib.asynccontextmanager
    async def _busy(self) -> AsyncIterator[None]:
        """While a command blocks, tell the host every ``keepalive_s`` (M113)."""
        if self._busy_now:
            yield
            return

        async def keepalive() -> None:
            while self.keepalive_s > 0:
                await asyncio.sleep(self.keepalive_s)
                self.write("echo:busy: processing")

        self._busy_now = True
        task = asyncio.create_task(keepalive())
        try:
            yield
        finally:
            self._busy_now = False
            task.cancel()


class Signal:
    """Wakes every waiter whenever the planner changes; can be fired from plain callbacks."""

    def __init__(self) -> None:
        self._event = asyncio.Event()

    def fire(self) -> None:
        event, self._event = self._event, asyncio.Event()
        event.set()

    async def wait_for(self, predicate: Callable[[], bool]) -> None:
        while not predicate():
            await self._event.wait()


def _xyza(values: np.ndarray) -> str:
    return " ".join(f"{a}:{v:.2f}" for a, v in zip(AXES, values, strict=True))


def _emergency_code(text: str) -> str | None:
    """The command the emergency parser sees: M108, M112 or M410 (after any line number)."""
    m = re.match(r"\s*(?:N\d+\s*)?(M(?:108|112|410))(?![0-9])", text)
    return m.group(1) if m else None
