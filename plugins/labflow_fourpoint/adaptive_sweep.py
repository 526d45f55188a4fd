"""The opt-in adaptive sweep: coarse to fine, stopping once G_ph is known well enough.

The paper's sweep takes every voltage of its grid (40 from -40 to 40 V), dark and then lit.
The adaptive sweep (``sweep: {mode: adaptive}`` in the ``fourpoint`` params) takes the same
grid's voltages in coarse-to-fine order (:func:`coarse_to_fine`: the middle, the ends, then
each time the voltage farthest from those taken), in stages of ``min_points`` per curve, then
twice as many, up to ``max_points``. Each stage is one list sweep per curve, so the points of
a stage jump about the range rather than climbing it. After each stage, with both curves on
the same voltages, it stops when

* each curve is straight: neither a bend (a cubic's departure from the line) nor a
  hysteresis (a current that depends on the step into each point, up or down and how far) is
  both significant (p < 0.01) and material (more than ``max_bend`` of the line's swing over
  the points), and the meter flagged nothing (compliance, overflow);
* G_ph's 95 % interval, from the dark and lit fits' standard errors, is within
  ``tolerance`` of G_ph.

A curve that fails the check falls back at once to the paper's full sweep (dark and lit,
every grid voltage, climbing), which becomes the measurement; so does a stage at
``max_points`` whose interval is still too wide. The adaptive points taken before a fall-back
are kept with the measurement. A contact with no signal (an open circuit, the noise floor)
stops at its first stage: its flag is the same on any number of points.

The LEDs: the first stage is dark, LEDs on, lit. A later stage takes its lit points first,
while the LEDs are still on, then switches them off, waits out their decay and takes its dark
points; the next the other way round: each extra stage costs one switch, not two.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Literal, Protocol

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, model_validator

from labflow_fourpoint.analysis import QualityLimits, photoconductance


def _stats():
    """scipy.stats, imported when a sweep is judged: it takes about a second to import, and
    every ``labflow`` command loads this plugin."""
    from scipy import stats

    return stats


ALPHA = 0.01  # a bend or hysteresis counts only when this unlikely to be the noise's
CONFIDENCE = 0.95  # the G_ph interval the tolerance bounds
NO_SIGNAL = ("open-circuit", "noise-floor")  # flags more points cannot lift
MEMORIES = (0.0, 0.3, 0.5, 0.7, 0.8, 0.9)  # a lag's share left one point later, tried in turn

Lap = Callable[[str], None]


class SweepParams(BaseModel):
    """The ``sweep`` param of the ``fourpoint`` effector."""

    model_config = ConfigDict(extra="forbid")

    mode: Literal["full", "adaptive"] = Field(
        "full", description="full: the paper's sweep, every voltage dark and lit; adaptive: "
        "coarse to fine, stopping once G_ph is within tolerance on straight curves")
    tolerance: float = Field(0.01, gt=0, le=0.5, description="stop when G_ph's 95 % interval "
                             "is within +- this share of G_ph")
    min_points: int = Field(8, ge=6, le=100, description="voltages per curve, first stage")
    max_points: int = Field(20, ge=6, le=100, description="voltages per curve at most; then "
                            "the full sweep")
    max_bend: float = Field(0.01, gt=0, le=1, description="the largest bend or hysteresis a "
                            "straight curve may show, as a share of its line's swing")

    @model_validator(mode="after")
    def _stages(self) -> SweepParams:
        if self.min_points > self.max_points:
            raise ValueError(f"min_points ({self.min_points}) is more than max_points "
                             f"({self.max_points})")
        return self


class Curve(Protocol):
    """One sweep's readings: what the host's sweeps return."""

    voltage: np.ndarray
    current: np.ndarray
    flags: list[str]


class Host(Protocol):
    """What the adaptive sweep needs of the effector that runs it."""

    async def list_sweep(self, voltages: np.ndarray) -> Curve: ...
    async def full_sweeps(self, lap: Lap) -> tuple[Curve, Curve, float]: ...
    async def lights(self, on: bool) -> None: ...  # on and settled; off and dark again
    def lit_now(self) -> float: ...


@dataclass
class Points:
    """A curve's points as taken, in order, with the list sweep each came in (0, 1, ...)."""

    voltage: list[float] = field(default_factory=list)
    current: list[float] = field(default_factory=list)
    lists: list[int] = field(default_factory=list)
    flags: list[str] = field(default_factory=list)

    def add(self, curve: Curve) -> None:
        v = np.asarray(curve.voltage, float)
        self.lists += [self.lists[-1] + 1 if self.lists else 0] * len(v)
        self.voltage += v.tolist()
        self.current += np.asarray(curve.current, float).tolist()
        self.flags += [f for f in curve.flags if f not in self.flags]

    def arrays(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        return (np.array(self.voltage), np.array(self.current), np.array(self.lists))


@dataclass
class SweepRecord:
    """What the adaptive sweep did at one contact."""

    fell_back: bool
    reason: str  # why it fell back ("nonlinear dark", "interval", ...), "no signal" or ""
    points: int  # voltages per curve in the stored measurement
    taken: int  # readings taken in all, dark and lit, adaptive and full
    ci_rel: float  # G_ph's 95 % half-width over |G_ph| at its last stage (NaN: none)
    # The adaptive points (V, I_dark, I_light; NaN where lit was not reached) when the full
    # sweep replaced them.
    adaptive: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None


@dataclass
class Outcome:
    dark: tuple[np.ndarray, np.ndarray, list[str]]
    lit: tuple[np.ndarray, np.ndarray, list[str]]
    lit_s: float  # the LEDs' lit time at the middle of the lit points
    record: SweepRecord


def coarse_to_fine(n: int) -> list[int]:
    """Indices 0..n-1 of a grid, coarse to fine: the middle, both ends, then each time the
    index farthest from every one taken (the lowest of equals).

    The middle comes first because a sweep's first reading is the one nearest the LEDs'
    switch-on, where the light is still rising (0.2 % short of full 0.28 s after the 1 s
    settle): near 0 V that costs the photocurrent nothing, at an end it tilts the line."""
    if n <= 2:
        return list(range(n))
    order = [(n - 1) // 2, 0, n - 1]
    index = np.arange(n)
    gap = np.min([np.abs(index - k) for k in order], axis=0).astype(float)
    gap[order] = -1
    while len(order) < n:
        k = int(np.argmax(gap))
        order.append(k)
        gap = np.minimum(gap, np.abs(np.arange(n) - k))
        gap[order] = -1
    return order


def stage_counts(min_points: int, max_points: int) -> list[int]:
    """Points per curve after each stage: ``min_points``, doubling, up to ``max_points``."""
    counts = [min_points]
    while counts[-1] < max_points:
        counts.append(min(2 * counts[-1], max_points))
    return counts


def _fit(columns: Sequence[np.ndarray], y: np.ndarray) -> tuple[np.ndarray, float, np.ndarray]:
    """Least squares: coefficients, residual sum of squares, and their covariance."""
    a = np.column_stack(columns)
    coef, *_ = np.linalg.lstsq(a, y, rcond=None)
    resid = y - a @ coef
    rss = float(resid @ resid)
    dof = len(y) - a.shape[1]
    cov = np.linalg.pinv(a.T @ a) * (rss / dof if dof > 0 else math.inf)
    return coef, rss, cov


def bend(v: np.ndarray, i: np.ndarray) -> tuple[float, float]:
    """(size, p) of a curve's bend: how far a cubic through it departs from its line, as a
    share of the line's swing over the points, and the F-test's p that the cubic's two extra
    terms are noise. (0, 1) with too few points to say."""
    n = len(v)
    if n < 6:
        return 0.0, 1.0
    one = np.ones(n)
    line, rss1, _ = _fit([one, v], i)
    cubic, rss3, _ = _fit([one, v, v**2, v**3], i)
    span = np.linspace(v.min(), v.max(), 101)
    departure = np.polyval(cubic[::-1], span) - np.polyval(line[::-1], span)
    swing = abs(line[1]) * (v.max() - v.min())
    size = float(np.abs(departure).max() / swing) if swing > 0 else math.inf
    if rss3 <= 0:
        return size, 0.0 if rss1 > 0 else 1.0
    f = ((rss1 - rss3) / 2) / (rss3 / (n - 4))
    return size, float(_stats().f.sf(f, 2, n - 4))


def lag(v: np.ndarray, lists: np.ndarray, memory: float) -> tuple[np.ndarray, np.ndarray]:
    """A response that lags the bias: at each point, the steps taken so far in its list, each
    weighted ``memory`` per point since (``memory`` 0: the step into the point alone); and
    ``memory`` to the power of the point's place in its list, for the lag it came in with."""
    history, carried = np.zeros(len(v)), np.ones(len(v))
    for k in range(1, len(v)):
        if lists[k] == lists[k - 1]:
            history[k] = memory * history[k - 1] + (v[k] - v[k - 1])
            carried[k] = memory * carried[k - 1]
    return history, carried


def hysteresis(v: np.ndarray, i: np.ndarray, lists: np.ndarray) -> tuple[float, float]:
    """(size, p) of a curve's hysteresis: a current that lags the bias, c x :func:`lag`,
    beside the line (and, per list sweep, the lag it started with), at the memory that fits
    best; its largest part as a share of the line's swing, and the t-test's p that c is
    noise. (0, 1) with too few points to say."""
    n = len(v)
    starts = [(lists == k).astype(float) for k in np.unique(lists)]
    dof = n - 3 - len(starts)
    if dof < 2:
        return 0.0, 1.0
    best: tuple[float, float, float] | None = None  # (rss, size, p)
    for memory in MEMORIES:
        history, carried = lag(v, lists, memory)
        if not history.any():
            continue
        coef, rss, cov = _fit([np.ones(n), v, history, *(carried * s for s in starts)], i)
        swing = abs(coef[1]) * (v.max() - v.min())
        size = float(np.abs(coef[2] * history).max() / swing) if swing > 0 else math.inf
        se = math.sqrt(cov[2, 2]) if cov[2, 2] > 0 else 0.0
        p = float(2 * _stats().t.sf(abs(coef[2]) / se, dof)) if se else float(coef[2] == 0)
        if best is None or rss < best[0]:
            best = (rss, size, p)
    return (0.0, 1.0) if best is None else best[1:]


def judge(points: Points, max_bend: float) -> str:
    """Why a curve is not straight enough to stop on ("" when it is)."""
    if points.flags:
        return points.flags[0]  # compliance or overflow: the full sweep's flags decide
    v, i, lists = points.arrays()
    ok = np.isfinite(v) & np.isfinite(i)
    v, i, lists = v[ok], i[ok], lists[ok]
    size, p = bend(v, i)
    if size > max_bend and p < ALPHA:
        return "nonlinear"
    size, p = hysteresis(v, i, lists)
    if size > max_bend and p < ALPHA:
        return "hysteretic"
    return ""


def slope_se(v: np.ndarray, i: np.ndarray) -> tuple[float, float]:
    """The least-squares slope of ``i`` against ``v`` and its standard error."""
    coef, _, cov = _fit([np.ones(len(v)), v], i)
    return float(coef[1]), math.sqrt(max(cov[1, 1], 0.0))


def interval(v: np.ndarray, i_dark: np.ndarray, i_light: np.ndarray) -> tuple[float, float]:
    """G_ph = G_lit - G_dark and its 95 % half-width, from the two fits' standard errors
    (Student's t, its degrees of freedom Welch-Satterthwaite's for the two fits' n - 2 each;
    NaN with fewer than 3 points)."""
    ok = np.isfinite(v) & np.isfinite(i_dark) & np.isfinite(i_light)
    n = int(ok.sum())
    if n < 3:
        return math.nan, math.nan
    g_lit, se_lit = slope_se(v[ok], i_light[ok])
    g_dark, se_dark = slope_se(v[ok], i_dark[ok])
    var = se_lit**2 + se_dark**2
    quartic = se_lit**4 + se_dark**4
    dof = (n - 2) * var**2 / quartic if quartic > 0 else n - 2
    t = float(_stats().t.ppf(0.5 + CONFIDENCE / 2, dof))
    return g_lit - g_dark, t * math.sqrt(var)


async def adaptive_sweeps(host: Host, p: SweepParams, grid: np.ndarray, limits: QualityLimits,
                          lap: Lap) -> Outcome:
    """The adaptive sweep over ``grid`` (the full sweep's voltages) at one contact, with the
    LEDs off at the start; on return they may be on (the contact's make-safe switches them
    off)."""
    order = np.asarray(grid, float)[coarse_to_fine(len(grid))]
    counts = stage_counts(p.min_points, p.max_points)
    dark, lit = Points(), Points()
    lit_mid: list[tuple[float, int]] = []  # (lit time at a lit list's middle, its points)
    lit_on, reason, ci_rel, taken = False, "", math.nan, 0
    for stage, n in enumerate(counts):
        new = order[counts[stage - 1] if stage else 0:n]
        for points in ((lit, dark) if lit_on else (dark, lit)):
            wants_light = points is lit
            if wants_light != lit_on:
                await host.lights(wants_light)
                lit_on = wants_light
                if not stage:
                    lap("led_settle")
            start = host.lit_now()
            points.add(await host.list_sweep(new))
            taken += len(new)
            if wants_light:
                lit_mid.append((0.5 * (start + host.lit_now()), len(new)))
            if not stage:
                lap("lit_sweep" if wants_light else "dark_sweep")
            why = judge(points, p.max_bend)
            if why:
                reason = f"{why} {'lit' if wants_light else 'dark'}"
                break
        if stage:
            lap(f"refine_{stage}")
        if reason:
            break
        v, i_dark, _ = dark.arrays()
        i_light = np.array(lit.current)
        if any(f in NO_SIGNAL for f in photoconductance(v, i_dark, i_light, limits).flags):
            reason = "no signal"
            break
        g_ph, half = interval(v, i_dark, i_light)
        ci_rel = half / abs(g_ph) if g_ph else math.inf
        if ci_rel <= p.tolerance:
            break
        if stage == len(counts) - 1:
            reason = "interval"
    if not reason or reason == "no signal":
        v, i_dark, _ = dark.arrays()
        lit_s = sum(t * k for t, k in lit_mid) / max(1, sum(k for _, k in lit_mid))
        record = SweepRecord(False, reason, len(v), taken, ci_rel)
        return Outcome((v, i_dark, dark.flags), (v, np.array(lit.current), lit.flags),
                       lit_s, record)
    return await _fall_back(host, dark, lit, lit_on, reason, taken, ci_rel, lap)


async def _fall_back(host: Host, dark: Points, lit: Points, lit_on: bool, reason: str,
                     taken: int, ci_rel: float, lap: Lap) -> Outcome:
    """The paper's full sweep from the dark, keeping the adaptive points beside it."""
    if lit_on:
        await host.lights(False)
    full_dark, full_lit, lit_s = await host.full_sweeps(lambda step: lap(f"full_{step}"))
    n = len(full_dark.voltage)
    record = SweepRecord(True, reason, n, taken + n + len(full_lit.voltage), ci_rel,
                         _aligned(dark, lit))
    return Outcome((np.asarray(full_dark.voltage), np.asarray(full_dark.current),
                    list(full_dark.flags)),
                   (np.asarray(full_lit.voltage), np.asarray(full_lit.current),
                    list(full_lit.flags)), lit_s, record)


def _aligned(dark: Points, lit: Points) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(V, I_dark, I_light) over the voltages either curve reached: both take each stage's
    voltages in the same order, so one may only be short of the other; NaN where it is."""
    longer = dark if len(dark.voltage) >= len(lit.voltage) else lit
    v = np.array(longer.voltage)
    out = []
    for points in (dark, lit):
        i = np.full(len(v), math.nan)
        i[:len(points.current)] = points.current
        out.append(i)
    return v, out[0], out[1]
