"""Touchdown: bring the probe onto the surface without pressing more than 0.2 mm past it.

Every touchdown starts from an estimate of the local surface (a touch-off map, or a nominal
height), and no Z below ``estimate - 0.2 mm`` is ever commanded. Two ways to make contact:

* **Trusting the map**: a fast approach to ``clearance_mm`` above the estimate, then a slow
  approach to ``overtravel_mm`` below it. A caller that can tell contact (an open circuit
  says no) passes ``verify``; a failed attempt lifts and tries again slightly deeper.
* **Current onset**: with a source meter biasing the tips, descend in ``onset_step_mm`` steps
  and stop at the first current above the noise floor, then press ``overtravel_mm`` more. The
  probe is at most one step past the surface when the current appears, so the settings must
  keep ``onset_step_mm + overtravel_mm`` within the limit. The search may be narrowed to a
  window about a trusted estimate (each step costs a reading). A retry starts higher when
  current flowed already; after a full-depth descent found nothing it descends again, its
  steps offset by half a step. Nothing found in a narrowed window ends the touchdown.

So overtravel past the true surface is at most 0.2 mm plus however far the true surface lies
above the estimate; with current onset it is at most one step plus the press. After all
attempts fail the probe is lifted and the result says why.
"""

from __future__ import annotations

import math
from collections.abc import Awaitable, Callable
from dataclasses import dataclass
from typing import Any, Protocol, runtime_checkable

from labflow.protocols import Contact

MAX_OVERTRAVEL_MM = 0.2  # never press further than this past the surface


@runtime_checkable
class ZStage(Protocol):
    async def move_z(self, z: float, speed_mm_s: float | None = None) -> None: ...


@runtime_checkable
class ContactSensor(Protocol):
    """Anything that can tell whether the probe is touching right now."""

    async def touching(self) -> bool: ...


@dataclass(frozen=True)
class TouchPolicy:
    clearance_mm: float = 0.3
    overtravel_mm: float = 0.05
    fast_mm_s: float = 10.0
    slow_mm_s: float = 0.5
    retries: int = 2
    retry_step_mm: float = 0.05
    onset_step_mm: float = 0.02

    def __post_init__(self) -> None:
        if not 0 <= self.overtravel_mm <= MAX_OVERTRAVEL_MM:
            raise ValueError(f"overtravel must be within 0..{MAX_OVERTRAVEL_MM} mm")
        if self.onset_step_mm + self.overtravel_mm > MAX_OVERTRAVEL_MM + 1e-12:
            raise ValueError(
                f"onset step + overtravel must not exceed {MAX_OVERTRAVEL_MM} mm: the probe can "
                "be one step past the surface when current first flows"
            )
        if self.clearance_mm <= 0 or self.onset_step_mm <= 0 or self.retries < 0:
            raise ValueError("clearance and onset step must be positive, retries >= 0")


def floor_for(estimate_mm: float) -> float:
    """The lowest Z a touchdown may command over a surface estimated at ``estimate_mm``."""
    return estimate_mm - MAX_OVERTRAVEL_MM


def map_depths(policy: TouchPolicy) -> list[float]:
    """How far below the estimated surface each map-mode attempt goes, capped at the limit."""
    depths: list[float] = []
    for k in range(policy.retries + 1):
        depth = min(policy.overtravel_mm + k * policy.retry_step_mm, MAX_OVERTRAVEL_MM)
        if not depths or depth > depths[-1] + 1e-9:
            depths.append(depth)
    return depths


async def touch_down_map(
    stage: ZStage,
    estimate_mm: float,
    policy: TouchPolicy,
    verify: Callable[[], Awaitable[bool]] | None = None,
) -> Contact:
    """Touch down where the surface is believed to be at ``estimate_mm``."""
    top = estimate_mm + policy.clearance_mm
    depths = map_depths(policy)
    for attempt, depth in enumerate(depths, start=1):
        await stage.move_z(top, policy.fast_mm_s)
        await stage.move_z(estimate_mm - depth, policy.slow_mm_s)
        if verify is None or await verify():
            return Contact(True, estimate_mm - depth, estimate_mm, attempt, sensed=False)
    await stage.move_z(top, policy.fast_mm_s)
    return Contact(
        False, None, estimate_mm, len(depths), sensed=False,
        reason=f"no contact after {len(depths)} attempts down to {depths[-1]:.3g} mm below "
        f"the surface estimate {estimate_mm:.3f} mm",
    )


async def touch_down_sensed(
    stage: ZStage, estimate_mm: float, policy: TouchPolicy, sensor: ContactSensor,
    above_mm: float | None = None, below_mm: float | None = None,
) -> Contact:
    """Descend in steps from above ``estimate_mm`` until ``sensor`` reports contact.

    The search runs from ``above_mm`` above the estimate (default the clearance) down to
    ``below_mm`` below it (default, and at most, the limit). When current already flows at the
    top, the retry starts one clearance higher (at most twice the clearance above the
    estimate). When a full-depth descent finds nothing, the retry descends again.

    A narrowed window (``below_mm`` given) is for an estimate known to be good (a tracked
    one): each step costs a reading. Finding nothing in it ends the touchdown: the tips rest
    on something that does not conduct (a tip off the film), and pressing deeper there only
    presses harder; the caller widens its next window.
    """
    above = policy.clearance_mm if above_mm is None else min(above_mm, policy.clearance_mm)
    below = MAX_OVERTRAVEL_MM if below_mm is None else min(below_mm, MAX_OVERTRAVEL_MM)
    attempts = policy.retries + 1
    for attempt in range(1, attempts + 1):
        top, bottom = estimate_mm + above, estimate_mm - below
        await stage.move_z(top, policy.fast_mm_s)
        if getattr(sensor, "calibrated", True) is False:
            await sensor.calibrate()  # type: ignore[attr-defined]  # lifted: the floor
        if await sensor.touching():
            await stage.move_z(top + policy.clearance_mm, policy.fast_mm_s)
            if attempt < attempts and above < 2 * policy.clearance_mm - 1e-9:
                above = min(above + policy.clearance_mm, 2 * policy.clearance_mm)
                continue
            return Contact(
                False, None, estimate_mm, attempt, sensed=True,
                reason=f"current flows {above:.3g} mm above the surface "
                "estimate: the estimate is wrong, or the meter sees a short",
            )
        offset = (attempt - 1) % 2 * policy.onset_step_mm / 2  # a retry steps in between
        z = top - offset
        while z > bottom + 1e-9:
            z = max(z - policy.onset_step_mm, bottom)
            await stage.move_z(z, policy.slow_mm_s)
            if await sensor.touching():
                rest = max(z - policy.overtravel_mm, floor_for(estimate_mm))
                if rest < z:
                    await stage.move_z(rest, policy.slow_mm_s)
                return Contact(True, rest, z, attempt, sensed=True)
        await stage.move_z(top, policy.fast_mm_s)
        if below_mm is not None:
            return Contact(
                False, None, estimate_mm, attempt, sensed=True,
                reason=f"no current above the noise floor within {below:.3g} mm of the "
                f"surface estimate {estimate_mm:.3f} mm (a tip off the film?)",
            )
    return Contact(
        False, None, estimate_mm, attempts, sensed=True,
        reason=f"no current above the noise floor after {attempts} descents to "
        f"{below:g} mm below the surface estimate {estimate_mm:.3f} mm",
    )


class CurrentOnset:
    """Contact sensing with a source meter: a small bias, and a current above the noise floor.

    ``meter`` is a :class:`labflow.protocols.SourceMeter`; one reading is its
    ``measure_current(bias_v)`` when it has one, else ``sweep([bias_v])``. Without a given
    ``floor_a``, the floor is measured with the probe lifted (at the clearance height, before
    the first descent). The bias must make the least conductive sample's dark current stand
    well above the floor: 10 V does for the simulated slide's most resistive films (tens of
    pS dark conductance against a noise of about 10 pA on the 1 uA range).
    """

    def __init__(self, meter: Any, bias_v: float = 10.0, floor_a: float | None = None,
                 min_floor_a: float = 1e-12) -> None:
        self.meter, self.bias_v = meter, bias_v
        self.floor_a, self.min_floor_a = floor_a, min_floor_a

    @property
    def calibrated(self) -> bool:
        return self.floor_a is not None

    async def read(self) -> float:
        one = getattr(self.meter, "measure_current", None)  # one point, where a meter has it
        current = await one(self.bias_v) if one else (await self.meter.sweep([self.bias_v]))[-1]
        return float(abs(current)) if math.isfinite(current) else math.inf  # overflow: a short

    async def calibrate(self, samples: int = 8, sigmas: float = 6.0) -> float:
        """Set the floor from readings taken while lifted: mean + ``sigmas`` spreads."""
        values = [await self.read() for _ in range(samples)]
        mean = sum(values) / len(values)
        spread = math.sqrt(sum((v - mean) ** 2 for v in values) / len(values))
        self.floor_a = max(self.min_floor_a, mean + sigmas * spread, 2.0 * max(values))
        return self.floor_a

    async def touching(self) -> bool:
        if self.floor_a is None:
            await self.calibrate()
        assert self.floor_a is not None
        return await self.read() > self.floor_a
