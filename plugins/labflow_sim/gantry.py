"""The simulated gantry: where the probe head physically is, and what its tips touch.

Machine axes X, Y, Z, A in mm and degrees. X, Y and A are the head's XY/yaw command in the
core's ``PivotArm`` frame (the contact point is ``ProbeHead.contact``); Z is the height of the
probe tips in the slide's Z frame (mm, up: the glass top is near 1 mm).

A move is a :class:`Block`: every axis follows the slowest axis's trapezoid, scaled, so the
path is straight and the move takes ``max`` over the axes of the core's ``trapezoid_time``.

The tips are spring loaded. The circuit closes when every tip rests on a surface (the film,
bare glass, or the bed off the glass); driving further down compresses them, and past
``damage_mm`` of overtravel the film under the line is scratched. Moving in XY or yaw while a
tip touches drags it across the film. All of it is written to the truth log when it happens.

The mechanics are a real bench's (``realism``): the true contact pose comes from the axes'
scale, non-orthogonality and backlash and the yaw head's true arm, zero and contact line, and
the probe height drifts with time; the slide lies on the bed as its last exchange put it. So
``ProbeState.pose`` and the tips are on the slide as it was imaged, where the slide's truth
is. Each touchdown makes a :class:`~labflow_sim.realism.Contact`; ``on_contact`` hears, at
each lift, what the touchdown really did (``contacts.jsonl``).
"""

from __future__ import annotations

import asyncio
import math
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from labflow import clock
from labflow.geometry import Pose
from labflow.kinematics import AxisLimits, MotionModel, trapezoid_position, trapezoid_time
from labflow_sim.head import ProbeHead
from labflow_sim.realism import IDEAL, BenchErrors, Contact, Exchange, Mechanics
from labflow_sim.slide import Slide

AXES = "XYZA"
_SAMPLES = 32  # contact checks along one block
_FILM_MAX_MM = 0.065  # thicker than any film: a ceiling for "nothing to touch up here"


def _loop_time() -> float:
    try:
        return asyncio.get_running_loop().time()
    except RuntimeError:  # outside a loop (a test placing the head by hand): time stands still
        return 0.0


@dataclass
class Block:
    """One rest-to-rest move in machine coordinates, led by its slowest axis group."""

    start: np.ndarray
    end: np.ndarray
    lead_distance: float
    lead_limits: AxisLimits
    duration: float
    t0: float = math.nan

    def fraction(self, elapsed: float) -> float:
        """Share of the path covered after ``elapsed`` seconds (0..1)."""
        if elapsed >= self.duration or self.lead_distance <= 0:
            return 1.0
        if elapsed <= 0:
            return 0.0
        covered = trapezoid_position(elapsed, self.lead_distance, self.lead_limits)
        return covered / self.lead_distance

    def at(self, t: float) -> np.ndarray:
        return self.start + self.fraction(t - self.t0) * (self.end - self.start)

    def time_of(self, s: float) -> float:
        """Seconds after the start at which the path share reaches ``s`` (bisection)."""
        lo, hi = 0.0, self.duration
        for _ in range(50):
            mid = 0.5 * (lo + hi)
            if self.fraction(mid) < s:
                lo = mid
            else:
                hi = mid
        return hi


def plan_block(start: np.ndarray, end: np.ndarray, feed: float | None,
               model: MotionModel) -> Block:
    """A coordinated move. ``feed`` (units/s) caps XY and Z speed, and yaw's when only yaw moves."""
    start, end = np.asarray(start, float), np.asarray(end, float)
    d = end - start
    dxy, dz, da = math.hypot(d[0], d[1]), abs(d[2]), abs(d[3])
    linear = dxy > 0 or dz > 0

    def capped(axis: AxisLimits, cap: bool) -> AxisLimits:
        return AxisLimits(min(feed, axis.speed), axis.accel) if cap and feed else axis

    groups = [(dxy, capped(model.xy, True)), (dz, capped(model.z, True)),
              (da, capped(model.yaw, not linear))]
    times = [float(trapezoid_time(dist, lim)) if dist > 0 else 0.0 for dist, lim in groups]
    lead = int(np.argmax(times))
    return Block(start, end, groups[lead][0], groups[lead][1], times[lead])


def axis_block(start: np.ndarray, axis: int, target: float, limits: AxisLimits) -> Block:
    """A single-axis move at its own limits (homing)."""
    end = np.array(start, float)
    end[axis] = target
    dist = abs(target - start[axis])
    return Block(np.array(start, float), end, dist, limits,
                 float(trapezoid_time(dist, limits)) if dist > 0 else 0.0)


@dataclass(frozen=True)
class ProbeState:
    """The probe at one instant: its contact pose, outer tips and whether the circuit is closed."""

    pose: Pose
    a: np.ndarray
    b: np.ndarray
    z: float
    closed: bool
    overtravel_mm: float


@dataclass
class Gantry:
    """The physical head: a position, the block being executed, and the contact it makes."""

    slide: Slide
    head: ProbeHead
    log: object  # anything with record(kind, t_sim, **data)
    damage_mm: float = 0.5
    bed_z_mm: float = 0.0
    bench: BenchErrors = IDEAL
    pos: np.ndarray = field(default_factory=lambda: np.zeros(4))
    block: Block | None = None
    exchange: Exchange = field(default_factory=Exchange)
    on_contact: Callable[[dict], None] | None = None

    def _set_ceiling(self) -> None:
        g = self.slide.glass_mm
        u, v = np.meshgrid(np.linspace(g[0], g[2], 41), np.linspace(g[1], g[3], 41))
        self._ceiling = float(np.max(self.slide.surface.z(u, v))) + _FILM_MAX_MM

    def load(self, slide: Slide, exchange: Exchange | None = None) -> None:
        """Put another slide on the bed, lying ``exchange`` off where it was imaged; refused
        while the probe touches anything."""
        if self._touching or self.probe().closed:
            raise RuntimeError("the slide cannot be exchanged with the probe down")
        self.slide = slide
        self.exchange = exchange or Exchange()
        self._set_ceiling()
        self._memo = None

    def __post_init__(self) -> None:
        self.mechanics = Mechanics(self.bench, self.head.r0_mm)
        self.contact: Contact | None = None  # the touchdown's contact while the circuit is closed
        self._contact_rng = np.random.default_rng([self.bench.seed, 0xC0C7])
        self._touchdown: dict | None = None
        self._t_open = _loop_time()  # the Z drift runs from here
        self._set_ceiling()
        self._closed = False
        self._touching = False
        self._damaged = False
        self._max_over = 0.0
        self._memo: tuple[tuple[float, ...], ProbeState] | None = None

    # -- where --

    def position(self, t: float | None = None) -> np.ndarray:
        """Machine position now (or at ``t`` within the block being executed)."""
        if self.block is None:
            return self.pos.copy()
        return self.block.at(asyncio.get_running_loop().time() if t is None else t)

    @property
    def moving(self) -> bool:
        return self.block is not None

    def surface_at(self, pts: np.ndarray) -> np.ndarray:
        """What a tip rests on at each point (..., 2): glass top plus film, or the bed."""
        pts = np.asarray(pts, float)
        g = self.slide.glass_mm
        on = (pts[..., 0] >= g[0]) & (pts[..., 0] <= g[2]) & (pts[..., 1] >= g[1]) & (
            pts[..., 1] <= g[3])
        z = np.asarray(self.slide.surface_z(pts[..., 0], pts[..., 1]), float)
        return np.where(on, z, self.bed_z_mm)

    def true_pose(self, p: np.ndarray) -> Pose:
        """The contact pose a machine position really makes, on the slide as it was imaged."""
        return self.exchange.to_slide(self.mechanics.contact(p[0], p[1], p[3]))

    def intended_pose(self, p: np.ndarray) -> Pose:
        """The contact pose labflow means by a machine position (the nominal arm)."""
        return self.head.contact(Pose(p[0], p[1], p[3]))

    def tip_z(self, z: float | np.ndarray, t: float | None = None) -> float | np.ndarray:
        """The tips' true height for a machine Z at loop time ``t`` (default now): the drift."""
        if not self.bench.z_drift_um_per_h:
            return z
        return z + self.mechanics.z_drift_mm((_loop_time() if t is None else t) - self._t_open)

    def tips_at(self, positions: np.ndarray) -> np.ndarray:
        """(n, tips, 2) tip positions for machine positions (n, 4)."""
        return np.stack([self.head.tips_for(self.true_pose(p)) for p in positions])

    def probe(self, t: float | None = None) -> ProbeState:
        """The probe's contact state now (or at ``t``)."""
        p = self.position(t)
        z = float(self.tip_z(p[2], t))
        key = (*p.tolist(), z, *self.mechanics.lag.tolist())
        if self._memo is not None and self._memo[0] == key:
            return self._memo[1]
        pose = self.true_pose(p)
        tips = self.head.tips_for(pose)
        s = self.surface_at(tips)
        state = ProbeState(pose, tips[0], tips[-1], z, bool(z <= s.min()), float(s.max() - z))
        self._memo = (key, state)
        return state

    def place(self, position: np.ndarray) -> None:
        """Put the head at a machine position by hand (tests, benchmarks): no move, no log."""
        if self.block is not None:
            raise RuntimeError("the head is moving")
        self.pos = np.array(position, float)
        self._settle()

    # -- moving --

    async def run(self, block: Block) -> None:
        """Execute ``block`` in modelled time, logging contact events as they happen."""
        loop = asyncio.get_running_loop()
        block.t0 = loop.time()
        self.mechanics.moved(block.start, block.end)
        self.block = block
        done = False
        try:
            for s, kind, data in self._contact_events(block):
                await asyncio.sleep(block.t0 + block.time_of(s) - loop.time())
                self._event(kind, data)
            await asyncio.sleep(block.t0 + block.duration - loop.time())
            done = True
        finally:  # cancelled (a kill, a quick stop): the head stops where it is
            self.pos = block.end.copy() if done else block.at(loop.time())
            self.block = None
            self._settle()

    def _settle(self) -> None:
        """Bring the contact bookkeeping up to date with where the head came to rest."""
        state = self.probe()
        self._closed = state.closed
        if state.closed:
            self._max_over = max(self._max_over, state.overtravel_mm)
            if self.contact is not None:
                self.contact.settle(state.overtravel_mm)
        self._touching = state.overtravel_mm > 0
        if not self._touching:
            self._damaged = False

    # -- contact --

    def _contact_events(self, block: Block) -> list[tuple[float, str, dict]]:
        """(path share, kind, data) of the contact events along ``block``, in order."""
        if min(block.start[2], block.end[2]) > self._ceiling and not self._touching:
            return []
        s = np.linspace(0.0, 1.0, _SAMPLES + 1)
        pos = block.start + s[:, None] * (block.end - block.start)
        surf = self.surface_at(self.tips_at(pos))
        z = self.tip_z(pos[:, 2], block.t0)
        gap = z - surf.min(1)  # <= 0: every tip down, the circuit closes
        touch = surf.max(1) - z  # > 0: some tip touches; how far it is compressed

        def cross(f: np.ndarray, k: int, level: float = 0.0) -> float:
            f0, f1 = f[k - 1] - level, f[k] - level
            w = f0 / (f0 - f1) if f0 != f1 else 1.0
            return float(s[k - 1] + w * (s[k] - s[k - 1]))

        events: list[tuple[float, str, dict]] = []
        closed, damaged, dragged = self._closed, self._damaged, False
        moves_xy = bool(np.any(block.end[[0, 1, 3]] != block.start[[0, 1, 3]]))
        for k in range(len(s)):
            if moves_xy and not dragged and touch[k] > 0:
                dragged = True
                events.append((0.0 if k == 0 else cross(touch, k), "drag", {}))
            if k == 0:
                continue
            if not closed and gap[k] <= 0:
                closed = True
                events.append((cross(gap, k), "touchdown", {}))
            if closed and not damaged and touch[k] > self.damage_mm:
                damaged = True
                events.append((cross(touch, k, self.damage_mm), "damage",
                               {"overtravel_mm": float(touch.max())}))
            if closed and gap[k] > 0:
                closed = False
                events.append((cross(gap, k), "lift", {}))
            if touch[k] <= 0:
                damaged = False
        return events

    def _event(self, kind: str, data: dict) -> None:
        t = clock.get().now()
        state = self.probe()
        pose = state.pose
        where = {"x_mm": float(pose.x), "y_mm": float(pose.y), "yaw_deg": float(pose.theta_deg),
                 "z_mm": state.z}
        if kind == "touchdown":
            self._closed, self._max_over = True, 0.0
            film = self.slide.film_at(pose.x, pose.y)
            surf = self.surface_at(self.head.tips_for(pose))
            self.log.record("touchdown", t, **where, surface_min_mm=float(surf.min()),
                            surface_max_mm=float(surf.max()), film=film.id if film else None)
            self.contact = Contact.draw(self.bench, self._contact_rng)
            self._touchdown = {"t_sim": t, "intended": self.intended_pose(self.position()),
                               "actual": pose, "poor_at_touchdown": self.contact.poor}
        elif kind == "lift":
            self._closed = False
            self.log.record("lift", t, **where, max_overtravel_mm=self._max_over)
            if self.on_contact is not None and self._touchdown is not None:
                assert self.contact is not None
                self.on_contact({**self._touchdown, "t_lift": t, "contact": self.contact,
                                 "overtravel_mm": self._max_over})
            self.contact, self._touchdown = None, None
            self._max_over = 0.0
        elif kind == "damage":
            self._damaged = True
            self._max_over = max(self._max_over, data["overtravel_mm"])
            if self.slide.record_damage(state.a, state.b, data["overtravel_mm"], t) is None:
                self.log.record("overtravel", t, **where, overtravel_mm=data["overtravel_mm"])
        elif kind == "drag":
            self.log.record("drag", t, **where)
