"""G_ph from dark and lit sweeps, and the flags that keep bad contacts out of the results."""

from __future__ import annotations

import math

import numpy as np
import pytest

from labflow_fourpoint.analysis import photoconductance

V = np.linspace(-40, 40, 40)
NOISE = 2e-11


def sweeps(g_dark: float, g_ph: float, seed: int = 0, noise: float = NOISE):
    rng = np.random.default_rng(seed)
    dark = g_dark * V + noise * rng.standard_normal(V.size)
    lit = (g_dark + g_ph) * V + noise * rng.standard_normal(V.size)
    return dark, lit


@pytest.mark.parametrize("g_ph", [6e-9, 5e-8, 2e-7])
def test_slope_of_the_photocurrent_recovers_g_ph(g_ph):
    dark, lit = sweeps(0.01 * g_ph, g_ph)
    fit = photoconductance(V, dark, lit)
    assert fit.ok, fit.flags
    assert fit.g_ph_S == pytest.approx(g_ph, rel=2e-3)
    assert fit.g_dark_S == pytest.approx(0.01 * g_ph, rel=0.05)
    assert fit.r2 > 0.999
    assert fit.residual_A == pytest.approx(NOISE * math.sqrt(2), rel=0.4)


def test_an_offset_current_does_not_tilt_the_slope():
    dark, lit = sweeps(1e-10, 5e-8)
    fit = photoconductance(V, dark + 3e-9, lit + 1e-8)
    assert fit.g_ph_S == pytest.approx(5e-8, rel=2e-3)


def test_open_circuit_is_flagged_and_reports_no_g_ph():
    rng = np.random.default_rng(1)
    fit = photoconductance(V, NOISE * rng.standard_normal(40), NOISE * rng.standard_normal(40))
    assert fit.flags == ["open-circuit"]
    assert math.isnan(fit.g_ph_S) and not fit.ok


def test_photocurrent_at_the_noise_floor_is_flagged():
    dark, lit = sweeps(5e-8, 2e-12)  # a conducting film that barely responds to light
    fit = photoconductance(V, dark, lit)
    assert "noise-floor" in fit.flags and math.isnan(fit.g_ph_S)


def test_an_intermittent_contact_fits_badly_and_is_flagged():
    dark, lit = sweeps(1e-9, 5e-8)
    lit[np.random.default_rng(2).random(40) < 0.3] = 0.0  # the tips lose the film at times
    fit = photoconductance(V, dark, lit)
    assert fit.r2 < 0.98
    assert "poor-contact" in fit.flags and math.isnan(fit.g_ph_S)


def test_instrument_flags_carry_through_and_nan_points_are_dropped():
    dark, lit = sweeps(1e-9, 5e-8)
    lit[0] = np.nan
    fit = photoconductance(V, dark, lit, instrument_flags=["overflow"])
    assert fit.flags == ["overflow"] and math.isnan(fit.g_ph_S)
    assert fit.r2 > 0.999  # the fit itself was made on the 39 good points
