"""The adaptive sweep's parts on synthetic curves: the order, the stages, the interval, the
straightness checks and the stopping rule (labflow_fourpoint.adaptive_sweep).

The curves here are made with known physics and noise, so each verdict can be checked
against what made them; tests/instruments/test_adaptive_sim.py runs it on the simulated lab.
"""

from __future__ import annotations

import asyncio
import math
from dataclasses import dataclass, field

import numpy as np
import pytest
from pydantic import ValidationError

from labflow_fourpoint.adaptive_sweep import (
    Points,
    SweepParams,
    adaptive_sweeps,
    bend,
    coarse_to_fine,
    hysteresis,
    interval,
    judge,
    stage_counts,
)
from labflow_fourpoint.analysis import QualityLimits
from labflow_fourpoint.effector import FourPointParams

GRID = np.linspace(-40, 40, 40)
G_DARK, G_PH = 2e-10, 2e-8


def test_coarse_to_fine_takes_every_index_once_ends_first_and_spreads_each_prefix():
    order = coarse_to_fine(40)
    assert sorted(order) == list(range(40))
    assert order[:3] == [19, 0, 39]  # the middle first: nearest 0 V while the LEDs rise
    assert coarse_to_fine(5) == [2, 0, 4, 1, 3]
    for k in (4, 8, 16):  # each stage's points leave no wide hole in the range
        taken = np.sort(GRID[order[:k]])
        assert np.diff(taken).max() <= 2 * 80 / (k - 1) + 1e-9
        assert taken[0] == -40 and taken[-1] == 40


def test_stages_double_up_to_the_most():
    assert stage_counts(8, 20) == [8, 16, 20]
    assert stage_counts(8, 8) == [8]
    assert stage_counts(6, 30) == [6, 12, 24, 30]


def test_the_interval_covers_the_true_g_ph_95_percent_of_the_time():
    rng = np.random.default_rng(7)
    v = GRID[coarse_to_fine(40)[:8]]
    sigma = 2e-9
    hits = 0
    trials = 2000
    for _ in range(trials):
        dark = G_DARK * v + rng.normal(0, sigma, v.size)
        lit = (G_DARK + G_PH) * v + 1e-9 + rng.normal(0, sigma, v.size)
        g, half = interval(v, dark, lit)
        hits += abs(g - G_PH) <= half
    assert 0.93 <= hits / trials <= 0.97
    # noiseless, the interval closes on the exact G_ph
    g, half = interval(v, G_DARK * v, (G_DARK + G_PH) * v)
    assert g == pytest.approx(G_PH, rel=1e-12) and half < 1e-12 * G_PH


def test_a_sinh_curve_is_bent_and_a_noisy_line_is_not():
    v = GRID[coarse_to_fine(40)[:8]]
    rng = np.random.default_rng(1)
    i_line = G_PH * v + rng.normal(0, 1e-4 * G_PH * 40, v.size)
    size, p = bend(v, i_line)
    assert size < 0.01 or p > 0.01
    i_bent = G_PH * 30 * np.sinh(v / 30)
    exact, _ = bend(v, i_bent)  # a cubic's departure from the line, at most 3.6 % of it
    assert exact == pytest.approx(0.036, abs=0.002)
    size, p = bend(v, i_bent + rng.normal(0, 1e-4 * G_PH * 40, v.size))
    assert size == pytest.approx(exact, rel=0.05) and p < 1e-6


def _lagging(v: np.ndarray, lists: np.ndarray, h: float, memory: float) -> np.ndarray:
    """A film whose ions lag the bias: G (V + h (V - x)), x following V point by point."""
    out, x = [], 0.0
    for k, level in enumerate(v):
        if k and lists[k] != lists[k - 1]:
            x = level  # a long pause between lists: relaxed at the new list's first level
        x = level + (x - level) * memory
        out.append(G_PH * (level + h * (level - x)))
    return np.array(out)


def test_a_lagging_curve_is_hysteretic_and_a_line_is_not():
    v = np.concatenate([GRID[coarse_to_fine(40)[:8]], GRID[coarse_to_fine(40)[8:16]]])
    lists = np.repeat([0, 1], 8)
    rng = np.random.default_rng(2)
    noise = rng.normal(0, 1e-4 * G_PH * 40, v.size)
    size, p = hysteresis(v, _lagging(v, lists, 0.2, 0.75) + noise, lists)
    assert size > 0.05 and p < 1e-6
    size, p = hysteresis(v, G_PH * v + noise, lists)
    assert size < 0.01 or p > 0.01
    # one list of the first stage is enough to see it
    size, p = hysteresis(v[:8], _lagging(v[:8], lists[:8], 0.2, 0.75) + noise[:8], lists[:8])
    assert size > 0.05 and p < 0.01


def test_judge_names_what_a_curve_fails_on():
    def points(i, flags=()):
        p = Points()
        p.voltage, p.current, p.lists, p.flags = list(v), list(i), [0] * len(v), list(flags)
        return p

    v = GRID[coarse_to_fine(40)[:8]]
    assert judge(points(G_PH * v), 0.01) == ""
    assert judge(points(G_PH * 30 * np.sinh(v / 30)), 0.01) == "nonlinear"
    assert judge(points(_lagging(v, np.zeros(8), 0.2, 0.75)), 0.01) == "hysteretic"
    assert judge(points(G_PH * v, ["compliance"]), 0.01) == "compliance"
    # a bend within the allowance is straight enough
    assert judge(points(G_PH * 300 * np.sinh(v / 300)), 0.01) == ""


@dataclass
class Reading:
    voltage: np.ndarray
    current: np.ndarray
    flags: list[str] = field(default_factory=list)


class SyntheticHost:
    """A contact made of known lines and noise: what the adaptive sweep asked it, in order."""

    def __init__(self, sigma: float, seed: int = 0) -> None:
        self.rng = np.random.default_rng(seed)
        self.sigma = sigma
        self.lit = False
        self.log: list[str] = []

    async def list_sweep(self, voltages):
        v = np.asarray(voltages, float)
        g = G_DARK + (G_PH if self.lit else 0.0)
        self.log.append(f"{'lit' if self.lit else 'dark'} {len(v)}")
        return Reading(v, g * v + self.rng.normal(0, self.sigma, v.size))

    async def full_sweeps(self, lap):
        self.log.append("full")
        self.lit = False
        dark = await self.list_sweep(GRID)
        self.lit = True
        return dark, await self.list_sweep(GRID), 1.0

    async def lights(self, on):
        self.log.append("on" if on else "off")
        self.lit = on

    def lit_now(self):
        return 0.0


def _run(host, **params):
    return asyncio.run(adaptive_sweeps(host, SweepParams(mode="adaptive", **params), GRID,
                                       QualityLimits(), lambda step: None))


def half_width_at(n: int, sigma: float) -> float:
    """The expected relative half-width of G_ph on the first n coarse-to-fine points."""
    from scipy import stats

    v = GRID[coarse_to_fine(40)[:n]]
    sxx = ((v - v.mean()) ** 2).sum()
    return stats.t.ppf(0.975, 2 * (n - 2)) * math.sqrt(2) * sigma / math.sqrt(sxx) / G_PH


def test_a_quiet_contact_stops_at_the_first_stage():
    sigma = 1e-11
    assert half_width_at(8, sigma) < 0.001
    out = _run(SyntheticHost(sigma))
    assert not out.record.fell_back and out.record.points == 8 and out.record.taken == 16
    assert out.record.ci_rel < 0.01
    assert len(out.dark[0]) == len(out.lit[0]) == 8


def test_a_noisier_contact_refines_lit_first_then_dark_and_stops_within_tolerance():
    sigma = 5.5e-9  # too wide on 8 points, within 1 % on 16
    assert half_width_at(8, sigma) > 0.011 and half_width_at(16, sigma) < 0.0085
    host = SyntheticHost(sigma, seed=3)
    out = _run(host)
    assert host.log == ["dark 8", "on", "lit 8", "lit 8", "off", "dark 8"]
    assert not out.record.fell_back and out.record.points == 16
    assert out.record.ci_rel <= 0.01
    np.testing.assert_array_equal(out.dark[0], out.lit[0])  # the same voltages, same order
    assert out.lit[1] is not None


def test_a_contact_too_noisy_for_the_tolerance_falls_back_to_the_full_sweep():
    host = SyntheticHost(2e-8, seed=4)
    out = _run(host)
    assert host.log[-3:] == ["full", "dark 40", "lit 40"]
    assert out.record.fell_back and out.record.reason == "interval"
    assert out.record.points == 40 and len(out.dark[0]) == 40
    v, dark, lit = out.record.adaptive  # what was taken first is kept
    assert len(v) == 20 and np.isfinite(dark).all() and np.isfinite(lit).all()
    assert out.record.taken == 40 + 80


def test_params_are_checked_with_one_clear_line():
    with pytest.raises(ValidationError, match="min_points .12. is more than max_points .10."):
        SweepParams(mode="adaptive", min_points=12, max_points=10)
    with pytest.raises(ValidationError, match="sweep.max_points .20. must be below points"):
        FourPointParams(points=16, sweep={"mode": "adaptive"})
    with pytest.raises(ValidationError, match="mode"):
        FourPointParams(sweep={"mode": "fast"})
    assert FourPointParams().sweep.mode == "full"  # the paper's sweep unless asked


def _row(film, valid, g, **sweep):
    return {"film": film, "pose": 0, "valid": valid, "fields": {"g_ph_S": g, **sweep}}


def test_bench_sweep_compares_the_same_contacts_and_counts_fall_backs_by_kind():
    from labflow_fourpoint.bench.sweep import compare

    full = [_row("A1", True, 1.0e-8), _row("A2", True, 2.0e-8), _row("A3", True, 3.0e-8),
            _row("A4", False, math.nan)]
    full = [r | {"arrays": {"voltage": np.zeros(40)}} for r in full]
    adaptive = [
        _row("A1", True, 1.01e-8, sweep_fell_back=False, sweep_taken=16),
        _row("A2", True, 2.0e-8, sweep_fell_back=True, sweep_taken=88),
        _row("A3", True, 2.97e-8, sweep_fell_back=False, sweep_taken=16),
        _row("A4", False, math.nan, sweep_fell_back=True, sweep_taken=96),
    ]
    kinds = {"A1": "ohmic", "A2": "nonlinear", "A3": "ohmic", "A4": "hysteretic"}
    r = compare(full, adaptive, kinds)
    assert r["contacts"] == 4 and r["compared"] == 3  # A4 is valid in neither
    assert r["fallback_rate"] == 0.5
    assert r["fallback_by_kind"]["ohmic"] == {"contacts": 2, "fell_back": 0}
    assert r["fallback_by_kind"]["hysteretic"] == {"contacts": 1, "fell_back": 1}
    assert r["readings_per_contact"] == {"full": 80.0, "adaptive": 54.0}
    stopped = r["g_ph_diff"]["stopped"]
    assert stopped["n"] == 2 and stopped["median"] == pytest.approx(0.01)
    assert r["g_ph_diff"]["fell_back"]["median"] == pytest.approx(0.0)


def test_bench_sweep_refuses_a_bad_film_count_in_one_line(capsys):
    from labflow.cli import main

    assert main(["bench", "sweep", "--films", "1"]) != 0
    err = capsys.readouterr().err.strip()
    assert err.splitlines() == [err] and "--films must be between 2 and 35" in err
