"""Films whose current is not ohmic: the ``iv`` section of the simulator config (opt-in).

By default every film is ohmic, I = G V. With ``iv`` a share of the films bends or lags:

* **nonlinear** (``nonlinear_share`` of the films): back-to-back barriers or space-charge
  limited transport, I = G V0 sinh(V / V0), with ``nonlinear_V`` = V0. Near 0 V it is the
  ohmic line; at |V| = V0 it carries 18 % more.
* **hysteretic** (``hysteretic_share``): mobile ions lag the field. A polarisation x follows
  the bias on the tips with time constant ``hysteresis_tau_s``; the film carries
  G (V + h (V - x)) with h = ``hysteresis``. Held at one voltage it relaxes to G V; just after
  a step of dV it reads h dV more, decaying. A slow monotone sweep keeps a constant lag (an
  offset, the slope is G); a sweep that jumps about reads each point by the step into it.

Which films: each film draws its own two uniform numbers from the lab seed and its index, so
the choice does not depend on the order of the contacts. The laws act when the source meter
sources voltage (sourcing current it stays V = I / G). The polarisation follows the source
meter's terminals, which are at 0 V while the probe is lifted between contacts.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np
from pydantic import BaseModel, ConfigDict, Field


class IvConfig(BaseModel):
    """The ``iv`` section: which share of the films is nonlinear or hysteretic, and how."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    nonlinear_share: float = Field(0.0, ge=0, le=1, description="share of nonlinear films")
    nonlinear_V: float = Field(30.0, gt=0, le=1000,
                               description="V0 of their I = G V0 sinh(V / V0)")
    hysteretic_share: float = Field(0.0, ge=0, le=1, description="share of hysteretic films")
    hysteresis: float = Field(0.2, ge=0, le=5,
                              description="h: the extra current just after a step, per volt "
                              "of the step, relative to G")
    hysteresis_tau_s: float = Field(1.0, gt=0, le=600,
                                    description="time constant of the ions' polarisation")

    @property
    def active(self) -> bool:
        return self.nonlinear_share > 0 or self.hysteretic_share > 0


class IvLaw:
    """The current-voltage law of the film under the probe, with the polarisation's state.

    ``film_at()`` names the index of the film the whole contact line lies on (-1: none).
    """

    def __init__(self, config: IvConfig, seed: int, film_at: Callable[[], int]) -> None:
        self.config = config
        self.seed = seed
        self.film_at = film_at
        self._kinds: dict[int, tuple[bool, bool]] = {}
        self._x = 0.0  # the polarisation, in volts of the bias it has followed
        self._held = 0.0  # the bias on the terminals since ``_since``
        self._since = 0.0

    def kind(self, film: int) -> tuple[bool, bool]:
        """(nonlinear, hysteretic) of film ``film``: the simulator's truth."""
        if film not in self._kinds:
            u = np.random.default_rng([self.seed, 0x1F1A, film]).random(2)
            self._kinds[film] = (bool(u[0] < self.config.nonlinear_share),
                                 bool(u[1] < self.config.hysteretic_share))
        return self._kinds[film]

    def _advance(self, t: float) -> None:
        dt = t - self._since
        if dt > 0:
            self._x = self._held + (self._x - self._held) * math.exp(
                -dt / self.config.hysteresis_tau_s)
            self._since = t

    def bias(self, level: float, t: float) -> None:
        """The terminals take ``level`` volts at loop time ``t``."""
        self._advance(t)
        self._held, self._since = float(level), max(self._since, t)

    def volts(self, level: float, t: float) -> float:
        """The voltage an ohmic film of the same G would need to carry this film's current at
        ``level`` volts at time ``t``: the reading is G times this."""
        self._advance(t)
        film = self.film_at()
        if film < 0:
            return level
        nonlinear, hysteretic = self.kind(film)
        v = level + (self.config.hysteresis * (level - self._x) if hysteretic else 0.0)
        if nonlinear:
            v0 = self.config.nonlinear_V
            v = v0 * math.sinh(v / v0)
        return v
