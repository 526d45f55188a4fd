"""Where the simulated probe is, read-only: for a plugin's own instrument simulator.

A plugin that simulates an instrument on the simulated lab (a contact probe, a gauge) asks
:func:`probe_contact` what the lab's probe touches right now, so that its simulated reading can
depend on the film, as the built-in source meter's does. It sees the contact as the lab's
physics has it; it cannot move anything or change the slide.

Which lab: ``lab`` is any address of an open ``sim-lab`` (in a recipe, e.g. ``${lab.camera}``);
None means the only lab open in this process.
"""

from __future__ import annotations

import asyncio
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

from labflow.errors import UsageError
from labflow.geometry import Pose

if TYPE_CHECKING:
    from labflow_sim.lab import SimLab

_OPEN: list[SimLab] = []  # the labs open in this process, filled by SimLab.open and close


@dataclass(frozen=True)
class ProbeContact:
    """The lab's probe at one instant (robot frame, mm)."""

    pose: Pose  # the contact segment's midpoint and yaw
    touching: bool  # every tip rests on the surface: the circuit is closed
    film: str | None  # the film the whole contact line lies on, None on glass or across an edge
    pressed_mm: float  # how far the tips are pushed below the surface they rest on (0: up)
    metadata: dict[str, Any]  # that film's metadata (composition, row, col); {} off film
    g_dark_S: float  # dark conductance along the contact line (0 unless touching one film)
    g_ph_S: float  # photoconductance there, before illumination
    illumination: float  # the lab's LEDs now, 0 (dark) to 1


def opened(lab: SimLab) -> None:
    _OPEN.append(lab)


def closed(lab: SimLab) -> None:
    if lab in _OPEN:
        _OPEN.remove(lab)


def probe_contact(lab: str | None = None) -> ProbeContact:
    """What the probe of the open lab ``lab`` (any of its addresses) touches, now."""
    sim = _lab_at(lab)
    state = sim.gantry.probe()
    g_dark, g_ph = sim.slide.conductance_along(state.a, state.b) if state.closed else (0, 0)
    on = sim.slide.segment_film(state.a, state.b) if state.closed else -1
    film = sim.slide.films[int(on)].to_film() if on >= 0 else None
    return ProbeContact(
        pose=state.pose, touching=state.closed, film=film.id if film else None,
        pressed_mm=max(state.overtravel_mm, 0.0) if state.closed else 0.0,
        metadata=dict(film.metadata) if film else {}, g_dark_S=float(g_dark),
        g_ph_S=float(g_ph),
        illumination=float(sim.leds.illumination(asyncio.get_running_loop().time())),
    )


def _lab_at(address: str | None) -> SimLab:
    if address is None:
        if len(_OPEN) == 1:
            return _OPEN[0]
        raise UsageError(f"{len(_OPEN)} simulated labs are open: name one by an address of it"
                         if _OPEN else "no simulated lab is open (declare a sim-lab device first)")
    for sim in _OPEN:
        if address in sim.addresses.values():
            return sim
    raise UsageError(f"no open simulated lab has the address '{address}'")
