"""The Marlin motion device: a contact point on a yaw arm, over pyserial-asyncio.

Poses name the contact point (DESIGN.md section 5). The driver turns a pose into the gantry
command with :class:`labflow.kinematics.PivotArm`, checks it against the envelope before a
byte is written, and sends XY and yaw in one ``G1`` followed by ``M400``. Z always moves
alone, and never down unless the last XY/yaw move to a checked pose has completed.

Every command's timeout comes from :class:`labflow.kinematics.MotionModel`: the time the
queued motion should take, times ``timeout_factor``, plus ``timeout_margin_s``.

After a disconnect the driver reconnects (bounded retries, growing waits) and forgets where it
is: nothing moves until it has homed again, which it does itself before the next move when
``rehome_after_reconnect`` is set.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import time
from collections.abc import Awaitable, Callable, Sequence
from pathlib import Path
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

from labflow import clock
from labflow.errors import tries
from labflow.geometry import Pose
from labflow.kinematics import ArmModel, AxisLimits, MotionModel, PivotArm, trapezoid_time
from labflow.protocols import Contact
from labflow_marlin import gcode
from labflow_marlin.link import MarlinDisconnected, MarlinError, MarlinLink, MarlinTimeout
from labflow_marlin.surface import MIN_POINTS, Fit, SurfaceMap, load_points
from labflow_marlin.touchdown import (
    MAX_OVERTRAVEL_MM,
    ContactSensor,
    TouchPolicy,
    floor_for,
    touch_down_map,
    touch_down_sensed,
)
from labflow_marlin.tracking import HeightTracker

log = logging.getLogger(__name__)

Range = tuple[float, float]


class EnvelopeError(MarlinError):
    """A target outside the travel envelope; nothing was sent."""


class ReconnectFailed(MarlinDisconnected):
    """The connection is gone and bounded reconnect attempts all failed."""


class NotHomedError(MarlinError):
    """The position is unknown (never homed, e-stop, or reconnect): home first."""


class Envelope(BaseModel):
    """Soft limits of the gantry command (X, Y, Z in mm, yaw in degrees)."""

    model_config = ConfigDict(extra="forbid")
    x: Range = (0.0, 150.0)
    y: Range = (0.0, 120.0)
    z: Range = (0.0, 30.0)
    yaw: Range = (0.0, 44.0)

    @field_validator("x", "y", "z", "yaw")
    @classmethod
    def _ordered(cls, value: Range) -> Range:
        if not value[0] < value[1]:
            raise ValueError(f"limits must be [low, high] with low < high, got {list(value)}")
        return value

    def violation(self, **axes: float) -> str:
        """'' when every given axis value is inside, else what is wrong, in words."""
        units = {"x": "mm", "y": "mm", "z": "mm", "yaw": "deg"}
        for axis, value in axes.items():
            lo, hi = getattr(self, axis)
            if not math.isfinite(value) or not lo - 1e-9 <= value <= hi + 1e-9:
                return (
                    f"{axis.upper()} {value:.3f} {units[axis]} is outside the envelope "
                    f"[{lo:g}, {hi:g}]"
                )
        return ""


class MarlinParams(BaseModel):
    """Settings of one Marlin-driven probe robot (a recipe's device params)."""

    model_config = ConfigDict(extra="forbid")
    port: str = Field(description="serial port, e.g. /dev/ttyACM0 or the simulator's pty")
    baudrate: int = Field(250000, gt=0)
    yaw_axis: Literal["A", "B", "C", "E"] = Field("A", description="G-code letter of yaw")
    envelope: Envelope = Field(default_factory=Envelope)
    r0_mm: float = Field(25.0, ge=0, description="arm length from yaw pivot to contact point")
    kinematics: str | None = Field(
        None, description="a calibration file whose 'kinematics' section (labflow calibrate "
        "--auto) corrects the arm and the axes, with backlash compensation")
    xy_speed_mm_s: float = Field(100.0, gt=0)
    xy_accel_mm_s2: float = Field(500.0, gt=0)
    z_speed_mm_s: float = Field(10.0, gt=0)
    z_accel_mm_s2: float = Field(100.0, gt=0)
    yaw_speed_deg_s: float = Field(90.0, gt=0)
    yaw_accel_deg_s2: float = Field(360.0, gt=0)
    homing_speeds: tuple[float, float, float] = Field(
        (50.0, 8.0, 45.0), description="G28 speeds of XY, Z, yaw (for its timeout)")
    homing_bump_mm: tuple[float, float, float] = Field(
        (5.0, 2.0, 5.0), description="back-off before the slow second touch: XY, Z, yaw")
    # The timing model (docs/simulator.md): travel 2 mm above the simulated lab's 1 mm glass
    # top, the last 0.3 mm (plus the 0.05 mm press) at 1 mm/s.
    travel_z_mm: float = Field(3.0, description="Z for XY/yaw moves, clear of the sample")
    clearance_mm: float = Field(0.3, gt=0, description="fast approach stops this far above")
    hop_mm: float | None = Field(
        None, gt=0, description="over a fitted surface map, lift and travel this far above the "
        "highest surface estimate along each move instead of at travel_z_mm (None: always "
        "travel_z_mm)")
    blend_mm: float | None = Field(
        0.15, gt=0, description="with hops, Z rises alone only to this far above the surface "
        "estimate, and the rest of the way to the hop height during the move itself (one G1 "
        "with Z), where that straight line stays this far above the estimate all along "
        "(None: Z always rises alone first)")
    z_slow_mm_s: float = Field(1.0, gt=0, description="final approach speed")
    overtravel_mm: float = Field(0.05, ge=0, le=MAX_OVERTRAVEL_MM, description="press past")
    contact_retries: int = Field(2, ge=0, le=5)
    retry_step_mm: float = Field(0.05, gt=0, le=MAX_OVERTRAVEL_MM)
    onset_step_mm: float = Field(0.02, gt=0, le=MAX_OVERTRAVEL_MM)
    surface_points: list[tuple[float, float, float]] | str | None = Field(
        None, description="touch-off [x, y, z] points, or a jog recording (YAML) holding them"
    )
    surface_fit: Fit = "plane"
    surface_z_mm: float | None = Field(None, description="nominal surface height, without a map")
    track_heights: bool = Field(
        True, description="feed each current-onset touchdown's height back into the surface "
        "estimate (follows Z drift and what the map misses); false trusts the map alone")
    track_length_mm: float = Field(6.0, gt=0, description="how far a found height informs")
    track_memory_s: float = Field(900.0, gt=0, description="how long a found height informs")
    onset_window_mm: float = Field(
        0.02, gt=0, le=MAX_OVERTRAVEL_MM, description="least half-width of a tracked onset "
        "search (it widens to 3x the estimate's recent misses, and by as much again where "
        "no height was found near, up to clearance_mm)")
    max_in_flight: int = Field(4, ge=1, le=32, description="unacknowledged lines at once")
    timeout_factor: float = Field(1.5, ge=1.0)
    timeout_margin_s: float = Field(2.0, gt=0)
    busy_grace_s: float = Field(5.0, gt=0, description="each busy keepalive allows this more")
    handshake_timeout_s: float = Field(2.0, gt=0)
    handshake_tries: int = Field(3, ge=1)
    reconnect_attempts: int = Field(5, ge=0)
    reconnect_delay_s: float = Field(0.25, ge=0, description="first wait; doubles, max 4 s")
    rehome_after_reconnect: bool = True
    verify_moves: bool = Field(True, description="confirm each move's end (not Z down) with M114")
    home_on_open: bool = Field(
        False, description="home once connected, so the run starts from a known position"
    )
    transcript: str | None = Field(None, description="append every line sent/received here")

    @model_validator(mode="after")
    def _onset_within_limit(self) -> MarlinParams:
        TouchPolicy(overtravel_mm=self.overtravel_mm, onset_step_mm=self.onset_step_mm)
        return self


# Where the surface is assumed to be, for estimates, when only a surface map gives it.
NOMINAL_SURFACE_Z_MM = 1.0


def motion_model(p: MarlinParams) -> MotionModel:
    """The shared motion model at these axis limits."""
    return MotionModel(
        xy=AxisLimits(p.xy_speed_mm_s, p.xy_accel_mm_s2),
        z=AxisLimits(p.z_speed_mm_s, p.z_accel_mm_s2),
        yaw=AxisLimits(p.yaw_speed_deg_s, p.yaw_accel_deg_s2),
    )


class Marlin:
    """A Marlin controller moving a contact point: the ``marlin`` device plugin."""

    Params = MarlinParams

    def __init__(self, **params: Any) -> None:
        self.params = p = MarlinParams(**params)
        self.motion_model = motion_model(p)
        self.arm = PivotArm(p.r0_mm)
        self.kinematics = load_kinematics(p.kinematics, p.r0_mm) if p.kinematics else None
        self._lag = (0.0, 0.0)  # how far X, Y trail their command (the model's backlash)
        self.policy = TouchPolicy(
            clearance_mm=p.clearance_mm, overtravel_mm=p.overtravel_mm,
            fast_mm_s=p.z_speed_mm_s, slow_mm_s=p.z_slow_mm_s, retries=p.contact_retries,
            retry_step_mm=p.retry_step_mm, onset_step_mm=p.onset_step_mm,
        )
        self.surface: SurfaceMap | None = None
        if p.surface_points is not None:
            points = (load_points(p.surface_points) if isinstance(p.surface_points, str)
                      else p.surface_points)
            self.surface = SurfaceMap.fit(points, p.surface_fit)
        # Hops (hop_mm) need a surface fitted for the sample on the bed, and none being mapped.
        self._fitted = self.surface is not None
        self._mapping = False
        # Heights found by current onset since the last map (see ``tracking``).
        self.tracker = HeightTracker(self._base_at, p.track_length_mm, p.track_memory_s)
        self.firmware = ""
        self.homes = 0  # G28s sent (a reconnect shows up here)
        self.reconnects = 0
        self._link: MarlinLink | None = None
        self._command: dict[str, float] | None = None  # last known gantry position; None=lost
        self._settled = False  # the last XY/yaw move completed (M400) at a checked pose
        self._ever_homed = False
        self._motion_until = 0.0  # clock time the queued motion should end
        self._transcript = Path(p.transcript) if p.transcript else None

    # -- estimates for dry runs (from the recipe's params; nothing is opened) --

    @staticmethod
    def estimate_move_s(params: MarlinParams, a: Pose, b: Pose) -> float:
        """Modelled seconds for an XY+yaw move from ``a`` to ``b``."""
        return motion_model(params).move_time(a, b)

    @staticmethod
    def estimate_touch_s(params: MarlinParams) -> float:
        """Modelled seconds to lower from the travel height to the surface and lift again, at
        the Z axis's limits (the slow final approach is not modelled)."""
        surface = NOMINAL_SURFACE_Z_MM if params.surface_z_mm is None else params.surface_z_mm
        return 2 * motion_model(params).z_time(params.travel_z_mm - surface)

    def __repr__(self) -> str:
        return f"<Marlin {self.params.port}>"

    # -- connection -------------------------------------------------------------------------

    async def open(self) -> None:
        """Connect and handshake (``M110 N0``, ``M115``); home only if ``home_on_open``."""
        await self._connect()
        if self.params.home_on_open:
            await self.home()

    async def close(self) -> None:
        if self._link is not None:
            await self._link.close()
            self._link = None

    async def __aenter__(self) -> Marlin:
        await self.open()
        return self

    async def __aexit__(self, *exc: object) -> None:
        await self.close()

    @property
    def homed(self) -> bool:
        return self._command is not None

    async def _connect(self) -> None:
        import serial
        import serial_asyncio

        p = self.params
        try:
            reader, writer = await serial_asyncio.open_serial_connection(
                url=p.port, baudrate=p.baudrate
            )
        except (OSError, serial.SerialException, ValueError) as exc:
            raise MarlinDisconnected(f"cannot open {p.port}: {_reason(exc)}") from None
        link = MarlinLink(
            reader, writer, name=f"Marlin on {p.port}", max_in_flight=p.max_in_flight,
            busy_grace_s=p.busy_grace_s, sync_s=p.timeout_margin_s,
            record=self._record if self._transcript else None,
            on_fail=lambda _: self._lose_position(),  # a broken link forgets the position
        )
        try:
            await self._handshake(link)
        except BaseException:
            await link.close()
            raise
        self._link = link

    async def _handshake(self, link: MarlinLink) -> None:
        """Line reset, then firmware info. No banner wait: pyserial flushes input on open."""
        p = self.params
        for _ in range(p.handshake_tries):
            try:
                async with clock.get().timeout(p.handshake_timeout_s):
                    await link.reset_numbering()
                break
            except (TimeoutError, MarlinTimeout):
                if not link.alive:
                    raise MarlinDisconnected(f"{p.port} closed during the handshake") from None
        else:
            raise MarlinTimeout(
                f"no answer from a Marlin on {p.port} to M110 "
                f"({tries(p.handshake_tries)} of {p.handshake_timeout_s:g} s)"
            )
        reply = await link.request("M115", p.handshake_timeout_s)
        self.firmware = next((r for r in reply if "FIRMWARE_NAME" in r), " ".join(reply))

    async def _ready(self) -> MarlinLink:
        """The live link, reconnecting (bounded, with growing waits) after a disconnect."""
        if self._link is not None and self._link.alive:
            return self._link
        if self._link is not None:
            await self._link.close()
            self._link = None
        self._lose_position()
        p = self.params
        delay = p.reconnect_delay_s
        last: Exception | None = None
        for _ in range(p.reconnect_attempts + 1):
            try:
                await self._connect()
                self.reconnects += 1
                log.warning("reconnected to %s; position unknown until homed", p.port)
                assert self._link is not None
                return self._link
            except MarlinError as exc:
                last = exc
                await clock.get().sleep(delay)
                delay = min(2 * delay, 4.0)
        raise ReconnectFailed(
            f"lost the Marlin on {p.port} and could not reconnect "
            f"({tries(p.reconnect_attempts + 1)}): {last}"
        )

    def _lose_position(self) -> None:
        self._command = None
        self._settled = False
        self._motion_until = 0.0

    def _record(self, direction: str, text: str) -> None:
        assert self._transcript is not None
        with self._transcript.open("a") as fh:
            fh.write(f"{time.time():.3f} {direction} {text}\n")

    # -- timing -----------------------------------------------------------------------------

    def timeout_for(self, seconds: float) -> float:
        """The deadline allowed for ``seconds`` of modelled motion."""
        return seconds * self.params.timeout_factor + self.params.timeout_margin_s

    def _queue_motion(self, seconds: float) -> float:
        """Account for a move and return the timeout for its commands."""
        now = clock.get().now()
        self._motion_until = max(self._motion_until, now) + seconds
        return self.timeout_for(self._motion_until - now)

    def homing_time(self) -> float:
        """Worst-case modelled G28, axis after axis: across the whole envelope at homing
        speed, back off by the bump, and touch again at half speed (as Marlin homes)."""
        p, env, m = self.params, self.params.envelope, self.motion_model
        groups = [("z", 1, m.z), ("x", 0, m.xy), ("y", 0, m.xy), ("yaw", 2, m.yaw)]
        total = 0.0
        for axis, k, limits in groups:
            lo, hi = getattr(env, axis)
            fast = AxisLimits(min(p.homing_speeds[k], limits.speed), limits.accel)
            slow = AxisLimits(fast.speed / 2, limits.accel)
            bump = p.homing_bump_mm[k]
            total += float(trapezoid_time(hi - lo, fast) + trapezoid_time(bump, fast)
                           + trapezoid_time(bump, slow))
        return total

    def move_time(self, target: dict[str, float], feed_mm_s: float) -> float:
        """Modelled seconds from the last known position to ``target``: the shared
        :class:`MotionModel`, for an XY+yaw move or a Z move alone at ``feed_mm_s``."""
        here = self._require_homed()
        m = self.motion_model
        if set(target) == {"z"}:
            z = AxisLimits(min(feed_mm_s, m.z.speed), m.z.accel)
            return MotionModel(m.xy, z, m.yaw).z_time(target["z"] - here["z"])
        if set(target) - {"z"} != {"x", "y", "yaw"}:
            raise ValueError(f"a move is XY and yaw together (with Z rising during a hop), or "
                             f"Z alone: {sorted(target)}")
        start = Pose(here["x"], here["y"], here["yaw"])
        xy = m.move_time(start, Pose(target["x"], target["y"], target["yaw"]))
        return max(xy, m.z_time(target.get("z", here["z"]) - here["z"]))

    # -- commands ---------------------------------------------------------------------------

    async def _run(self, command: str, timeout_s: float) -> list[str]:
        link = await self._ready()
        try:
            reply = await link.request(command, timeout_s)
        except MarlinTimeout:
            self._lose_position()  # a move may be half done: trust nothing until homed
            raise
        except MarlinDisconnected:
            self._lose_position()
            raise
        refusal = _refusal(reply)
        if refusal:
            raise MarlinError(f"Marlin on {self.params.port} refused '{command}': {refusal}")
        return reply

    async def _move(self, target: dict[str, float], feed_mm_s: float,
                    confirm: bool = True) -> None:
        """One G1 to ``target`` (gantry axes), then M400; only after checks passed."""
        letters = {"x": "X", "y": "Y", "z": "Z", "yaw": self.params.yaw_axis}
        seconds = self.move_time(target, feed_mm_s)
        timeout = self._queue_motion(seconds)
        words = {letters[axis]: value for axis, value in target.items()}
        link = await self._ready()
        moving = link.submit(gcode.move(feed_mm_s * 60.0, **words), timeout)
        done = link.submit("M400", timeout)
        replies = []
        for future in (moving, done):
            try:
                replies.append(await future)
            except MarlinError:
                self._lose_position()
                raise
        refusal = _refusal(replies[0]) or _refusal(replies[1])
        if refusal:
            self._lose_position()
            raise MarlinError(f"Marlin on {self.params.port} refused a move: {refusal}")
        if confirm and self.params.verify_moves:
            await self._confirm(target)
        if self._command is not None:
            self._command.update(target)

    async def _confirm(self, target: dict[str, float]) -> None:
        """M114 must report the target (to its 0.01 resolution), or the position is lost."""
        reported = await self._query_position()
        for axis, value in target.items():
            if abs(reported[axis] - value) > 0.0051 + 1e-9:
                self._lose_position()
                raise MarlinError(
                    f"after a move to {axis.upper()} {value:.3f} the Marlin on "
                    f"{self.params.port} reports {reported[axis]:.3f}: position not trusted"
                )

    def _check(self, **axes: float) -> None:
        problem = self.params.envelope.violation(**axes)
        if problem:
            raise EnvelopeError(problem + "; nothing was sent")

    def _require_homed(self) -> dict[str, float]:
        if self._command is None:
            raise NotHomedError(
                f"position of the Marlin on {self.params.port} is unknown: home it first"
            )
        return self._command

    async def home(self) -> None:
        """``G28``, then ``M114`` to learn where homing left the gantry."""
        self._settled = False
        await self._ready()
        self._motion_until = 0.0
        self._command = None
        self.homes += 1
        await self._run("G28", self._queue_motion(self.homing_time()))
        self._motion_until = 0.0
        self._command = await self._query_position()
        self._ever_homed = True

    async def adopt_position(self) -> None:
        """Trust the controller's own position: it stayed homed since an earlier session."""
        await self._ready()
        self._command = await self._query_position()
        self._ever_homed = True

    async def _query_position(self) -> dict[str, float]:
        for _ in range(2):  # a report garbled on the way back is simply asked for again
            reply = await self._run("M114", self.timeout_for(0.0))
            values = gcode.parse_position(reply)
            if values is not None:
                break
        else:
            raise MarlinError(f"Marlin on {self.params.port} gave no position: {reply!r}")
        yaw = values.get(self.params.yaw_axis, 0.0)
        return {"x": values["X"], "y": values["Y"], "z": values.get("Z", 0.0), "yaw": yaw}

    async def where(self) -> dict[str, float]:
        """Ask the controller (``M114``): gantry x, y, z, yaw and the contact point's x, y."""
        position = await self._query_position()  # 0.01 mm resolution: for display only
        contact = self._contact_of(Pose(position["x"], position["y"], position["yaw"]))
        return {**position, "contact_x": contact.x, "contact_y": contact.y}

    async def position(self) -> Pose:
        """The contact point's pose, from the last known gantry position."""
        c = self._require_homed()
        return self._contact_of(Pose(c["x"], c["y"], c["yaw"]))

    def set_kinematics(self, model: ArmModel | None) -> None:
        """Correct moves with ``model`` (a fitted arm), or with the nominal arm (None)."""
        if model is not None and abs(model.r0 - self.params.r0_mm) > 1e-6:
            raise MarlinError(f"the arm model is for r0 {model.r0:g} mm, this robot's is "
                              f"{self.params.r0_mm:g} mm")
        self.kinematics = model

    def _contact_of(self, command: Pose) -> Pose:
        if self.kinematics is None:
            return self.arm.contact_for(command)
        return self.kinematics.contact_for(command, self._lag)

    def command_for(self, pose: Pose) -> Pose:
        """The gantry XY/yaw that puts the contact point at ``pose`` (before backlash)."""
        model = self.kinematics
        if model is None:
            return self.arm.command_for(pose)
        cmd = model.command_for(pose)
        # The yaw zero shifts the reachable line angles: a yaw just past the yaw axis's
        # travel (by no more than the zero) is turned to the limit. The midpoint still lands
        # where asked; the line is off by that turn, at most the yaw zero.
        lo, hi = self.params.envelope.yaw
        limit = lo if cmd.theta_deg < lo else hi if cmd.theta_deg > hi else None
        if limit is not None and abs(cmd.theta_deg - limit) <= abs(model.yaw_zero_deg) + 1e-9:
            cmd = model.command_for(Pose(pose.x, pose.y, limit + model.yaw_zero_deg))
        return cmd

    def _compensated(self, cmd: Pose) -> tuple[dict[str, float], tuple[float, float]]:
        """The G1 target for ``cmd`` from the last command, backlash taken up by approaching
        from the side the model knows, and the lag each axis is left with."""
        target = {"x": cmd.x, "y": cmd.y, "yaw": cmd.theta_deg}
        if self.kinematics is None:
            return target, self._lag
        here = self._require_homed()
        (x, lag_x), (y, lag_y) = (self._approach(target[a], here[a], k)
                                  for k, a in enumerate(("x", "y")))
        return {**target, "x": x, "y": y}, (lag_x, lag_y)

    def _approach(self, target: float, here: float, axis: int) -> tuple[float, float]:
        """One axis's command and lag: where the carriage already stands at ``target`` (its
        command and lag as they are), nothing; else from the side the model knows. (A
        reversal there would only take up the backlash: a move that goes nowhere.)"""
        assert self.kinematics is not None
        if abs(here + self._lag[axis] - target) <= 1e-6:
            return here, self._lag[axis]
        return self.kinematics.approach(target, here, axis)

    def check_pose(self, pose: Pose) -> str:
        """'' if the contact pose can be reached, else why not (no I/O). With an arm model the
        command must stay inside from either side, backlash taken up or not."""
        if not pose.is_finite():
            return f"pose {pose} is not finite"
        cmd = self.command_for(pose)
        problem = self.params.envelope.violation(x=cmd.x, y=cmd.y, yaw=cmd.theta_deg)
        if problem or self.kinematics is None:
            return problem
        b = self.kinematics.backlash
        return self.params.envelope.violation(x=cmd.x - b[0], y=cmd.y - b[1])

    async def move_to(self, pose: Pose) -> None:
        """Put the contact point at ``pose``: lift if low, then one XY+yaw move and M400."""
        problem = self.check_pose(pose)
        if problem:
            raise EnvelopeError(f"contact pose ({pose.x:.3f}, {pose.y:.3f}, "
                                f"{pose.theta_deg:.2f}): {problem}; nothing was sent")
        self._check(z=self.params.travel_z_mm)
        cmd = self.command_for(pose)
        for attempt in range(2):
            try:
                await self._ensure_homed()
                rise = await self._rise_for(pose)
                target, lag = self._compensated(cmd)
                self._check(**target)  # the command really sent, backlash included
                if self._settled and self._at(target) and lag == self._lag:
                    # Already there, after a completed move (moved on to it earlier).
                    await self._lift_to(rise.get("z", 0.0))
                    return
                self._settled = False
                await self._move({**target, **rise}, self.params.xy_speed_mm_s)
                self._lag = lag
                self._settled = True
                return
            except ReconnectFailed:
                raise
            except MarlinDisconnected:
                # Moves are absolute: after a reconnect and re-home the same move is safe.
                if attempt or not self.params.rehome_after_reconnect:
                    raise

    def _at(self, target: dict[str, float]) -> bool:
        c = self._command
        return c is not None and all(abs(c[a] - v) <= 1e-9 for a, v in target.items())

    async def _ensure_homed(self) -> None:
        """Homed and connected, re-homing by itself only after a reconnect (if allowed)."""
        may_rehome = self._ever_homed and self.params.rehome_after_reconnect
        if not may_rehome:
            self._require_homed()  # before any I/O: an unhomed robot gets no bytes
        await self._ready()  # a reconnect forgets the position
        if self._command is None:
            if not may_rehome:
                self._require_homed()
            log.warning("re-homing the Marlin on %s before moving", self.params.port)
            await self.home()

    async def _lift_to_travel(self) -> None:
        await self._lift_to(self.params.travel_z_mm)

    async def _lift_to(self, z: float) -> None:
        """Raise Z to ``z`` if it is lower (never lowers: a move keeps the height it has)."""
        c = self._require_homed()
        if c["z"] < z - 1e-6:
            await self._move({"z": z}, self.params.z_speed_mm_s)

    async def _rise_for(self, pose: Pose) -> dict[str, float]:
        """Raise Z for a move to ``pose``: alone to the height it travels at; or, with hops
        and ``blend_mm``, alone only to ``blend_mm`` above the surface estimate here, the move
        rising the rest of the way (the Z it is to end at, for its G1), where the straight
        line from there to the hop height over ``pose`` stays ``blend_mm`` above the estimate
        at every sample along the way. Returns ``{"z": ...}`` for the move, or nothing."""
        clear = self._clear_z(pose)
        blend = self.params.blend_mm
        z = self._require_homed()["z"]
        if blend is None or not self._hopping() or z >= clear - 1e-6:
            await self._lift_to(clear)
            return {}
        path = self._path_to(pose)
        first = min(clear, max(z, self.surface_at(*path[0]) + blend))
        n = len(path) - 1
        if any(first + k / n * (clear - first) < self.surface_at(x, y) + blend - 1e-9
               for k, (x, y) in enumerate(path)):
            await self._lift_to(clear)  # the line would pass too close: rise alone
            return {}
        await self._lift_to(first)
        return {"z": clear} if clear > first + 1e-6 else {}

    def _hopping(self) -> bool:
        return (self.params.hop_mm is not None and self._fitted and not self._mapping
                and self._command is not None)

    def _path_to(self, to: Pose | None) -> list[tuple[float, float]]:
        """The contact point's way from here to ``to`` (or here alone), every 0.5 mm."""
        c = self._require_homed()
        here = self._contact_of(Pose(c["x"], c["y"], c["yaw"]))
        end = to or here
        steps = max(1, math.ceil(math.hypot(end.x - here.x, end.y - here.y) / 0.5))
        return [(here.x + k / steps * (end.x - here.x), here.y + k / steps * (end.y - here.y))
                for k in range(steps + 1)]

    def _clear_z(self, to: Pose | None = None) -> float:
        """The height to lift to before moving the contact point from where it is to ``to``
        (or before staying put): ``hop_mm`` above the highest surface estimate along the way,
        sampled every 0.5 mm, over a fitted map; else the travel height. Never above the
        travel height, which is what a move without a fitted map uses."""
        travel = self.params.travel_z_mm
        if not self._hopping():
            return travel
        assert self.params.hop_mm is not None
        highest = max(self.surface_at(x, y) for x, y in self._path_to(to))
        return min(travel, highest + self.params.hop_mm)

    async def move_z(self, z: float, speed_mm_s: float | None = None) -> None:
        """Z alone. Going below the travel height needs a completed move to a checked pose."""
        self._check(z=z)
        c = self._require_homed()
        if z < min(c["z"], self.params.travel_z_mm) - 1e-9 and not self._settled:
            raise MarlinError("refusing to lower Z: no completed move to a checked pose")
        speed = min(speed_mm_s or self.params.z_speed_mm_s, self.params.z_speed_mm_s)
        # A lift that did not happen would drag the tips: confirm it. Steps down are many
        # and small, and the next lift or move confirms where Z is.
        await self._move({"z": z}, speed, confirm=z > c["z"])

    async def lift(self) -> None:
        """Raise the probe clear of the sample (the safe state): to the travel height, or
        ``hop_mm`` above the surface estimate over a fitted map."""
        if self._command is not None:
            await self._lift_to(self._clear_z())

    # -- surface and touchdown ---------------------------------------------------------------

    def surface_at(self, x: float, y: float) -> float:
        """The surface estimate at (x, y) now: the map (or nominal height), followed by the
        heights current onset found since (unless ``track_heights`` is off)."""
        return self.tracker.z_at(x, y)

    def _base_at(self, x: float, y: float) -> float:
        if self.surface is not None:
            return self.surface.z_at(x, y)
        if self.params.surface_z_mm is not None:
            return self.params.surface_z_mm
        raise MarlinError(
            "no surface known: give surface_points (touch-off) or surface_z_mm, or map it"
        )

    async def touchdown(
        self,
        sensor: ContactSensor | None = None,
        verify: Callable[[], Awaitable[bool]] | None = None,
        wide: bool = False,
    ) -> Contact:
        """Bring the probe onto the surface under the contact point (see ``touchdown``).

        With ``sensor`` (e.g. :class:`~labflow_marlin.touchdown.CurrentOnset`) the surface is
        found by current onset, searched for in a window about the estimate as wide as its
        recent misses (``wide``: the whole clearance, as for a touch-off), and the height found
        updates the estimate. Otherwise the estimate is trusted and ``verify`` (when given)
        says whether an attempt made contact.
        """
        if not self._settled:
            raise MarlinError("touchdown needs a completed move to a checked pose first")
        contact = await self.position()
        estimate = self.surface_at(contact.x, contact.y)
        self._check(z=estimate + 2 * self.policy.clearance_mm)
        self._check(z=floor_for(estimate))
        if sensor is None:
            return await touch_down_map(self, estimate, self.policy, verify)
        window = None
        if not wide and self.params.track_heights:
            window = self.tracker.window(contact.x, contact.y, self.params.onset_window_mm,
                                         self.policy.clearance_mm)
        result = await touch_down_sensed(self, estimate, self.policy, sensor, window, window)
        if window is not None and not result.ok:
            self.tracker.missed(window)
        if result.ok and result.surface_mm is not None and self.params.track_heights:
            # The surface lies between this step and the one above: half a step up, on average.
            found = result.surface_mm + self.policy.onset_step_mm / 2
            self.tracker.add(contact.x, contact.y, found, clock.get().now(), scored=not wide)
        return result

    async def touch_off(self, sensor: ContactSensor) -> tuple[float, float, float]:
        """Find the surface under the contact point by current onset; lift; return x, y, z."""
        result = await self.touchdown(sensor, wide=True)
        await self.lift()
        if not result.ok:
            raise MarlinError(f"touch-off failed: {result.reason}")
        assert result.surface_mm is not None
        pose = await self.position()
        return (pose.x, pose.y, result.surface_mm + self.policy.onset_step_mm / 2)

    async def map_surface(
        self, points: Sequence[tuple[float, float] | Pose], sensor: ContactSensor,
        kind: Fit = "plane",
    ) -> SurfaceMap | None:
        """Touch off by current onset at each point (an (x, y) at yaw 0, or a contact pose)
        and start the surface estimate afresh from them: fitted as ``kind`` when enough
        touch-offs succeeded, else a plane, else their heights alone. A touch-off that finds no
        current (off a conductor) is left out. Returns the fitted map, None without one.

        Each touch-off looks for the surface about the height last found (drift included), not
        an old map's tilt: a new slide is flat about its nominal height, not about the last
        one's shape."""
        level = self.tracker.level()
        if level is not None:
            self.tracker.restart(lambda x, y: level)
        touched = []
        self._mapping, self._fitted = True, False  # a new surface: no hops until fitted
        try:
            for point in points:
                pose = point if isinstance(point, Pose) else Pose(point[0], point[1], 0.0)
                await self.move_to(pose)
                try:
                    touched.append(await self.touch_off(sensor))
                except MarlinError as exc:
                    if not self.homed:  # a fault, not a missed touch-off
                        raise
                    log.warning("surface map: %s at (%.2f, %.2f): left out", exc, pose.x,
                                pose.y)
        finally:
            self._mapping = False
        fit = next((k for k in (kind, "plane") if len(touched) >= MIN_POINTS[k]), None)
        try:
            surface = SurfaceMap.fit(touched, fit) if fit else None
        except ValueError:  # in a line
            surface = None
        if surface is not None:
            self.surface = surface
        self._fitted = surface is not None
        # The map's own points seed the estimate; its residual, how far to trust it at first.
        spread = surface.rms_mm if surface and surface.points > MIN_POINTS[surface.kind] else None
        self.tracker.restart(self._base_at, spread)
        now = clock.get().now()
        for x, y, z in touched:  # what the fit misses there is known locally
            self.tracker.add(x, y, z, now, scored=False)
        return surface

    async def press(self, contact: Contact, depth_mm: float) -> Contact:
        """Press a made contact ``depth_mm`` further down (a poor electrical contact often
        comes good), never past the overtravel limit below the surface it was made on: with
        a sensed surface the probe may already be one onset step past it. Returns the
        contact at its new rest; a contact already at the limit stays where it is."""
        if not contact.ok or contact.z_mm is None or contact.surface_mm is None:
            raise MarlinError("press needs a made contact (a touchdown that rests on a surface)")
        floor = floor_for(contact.surface_mm)
        if contact.sensed:
            floor += self.policy.onset_step_mm
        z = max(contact.z_mm - max(depth_mm, 0.0), floor)
        if z < contact.z_mm - 1e-9:
            await self.move_z(z, self.params.z_slow_mm_s)
        return dataclasses.replace(contact, z_mm=min(z, contact.z_mm))

    # -- stopping ---------------------------------------------------------------------------

    async def emergency_stop(self) -> None:
        """``M112`` at once, ahead of anything queued. The position is lost until re-homed."""
        link = self._link
        self._lose_position()
        self._ever_homed = False  # after an e-stop a person decides when to home again
        if link is None or not link.alive:
            return
        link.write_now("M112")
        await link.drain()
        link.fail(MarlinError(f"emergency stop sent to the Marlin on {self.params.port}"))

    async def stop(self) -> None:
        """Halt: an emergency stop if anything is moving, else nothing (the probe stays)."""
        link = self._link
        if link is not None and link.alive and link.in_flight:
            await self.emergency_stop()


def load_kinematics(path: str, r0_mm: float) -> ArmModel:
    """The arm model in a calibration file's ``kinematics`` section (one line if wrong)."""
    from labflow.errors import UsageError
    from labflow.userfiles import read_yaml

    doc, _ = read_yaml(path, "calibration file")
    section = doc.get("kinematics") if isinstance(doc, dict) else None
    if not isinstance(section, dict):
        raise UsageError(f"{path}: no 'kinematics' section (write one with labflow calibrate "
                         "--auto)")
    try:
        model = ArmModel.from_dict(section)
    except (KeyError, TypeError, ValueError) as exc:
        raise UsageError(f"{path}: damaged kinematics section ({exc})") from None
    if abs(model.r0 - r0_mm) > 1e-6:
        raise UsageError(f"{path}: its arm model is for r0 {model.r0:g} mm, the robot's r0_mm "
                         f"is {r0_mm:g}")
    return model


def _refusal(reply: list[str]) -> str:
    """The reply line saying a command was not carried out, if any."""
    for line in reply:
        if line.startswith("Error") or line.startswith("echo:Unknown command"):
            return line
        if line.startswith("echo:Home") and line.endswith("First"):
            return line
    return ""


def _reason(exc: BaseException) -> str:
    text = str(exc).strip() or type(exc).__name__
    return text.splitlines()[0]
