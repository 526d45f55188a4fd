"""`labflow_sim.contact.probe_contact`: what the simulated probe touches, read-only, for a
plugin's own instrument simulator."""

from __future__ import annotations

import numpy as np
import pytest

from labflow.errors import UsageError
from labflow.geometry import Pose
from labflow_sim import contact


def _put_probe(lab, film_id: str, dz_mm: float) -> None:
    """The head by hand above (dz > 0) or pressed into (dz < 0) a film's centre, yaw 20."""
    film = lab.slide.film(film_id)
    command = lab.head.arm.command_for(Pose(*film.center, 20.0))
    at = np.array([command.x, command.y, 0.0, command.theta_deg])
    surface = float(lab.gantry.surface_at(lab.gantry.tips_at(at[None]))[0].max())
    at[2] = surface + dz_mm
    lab.gantry.place(at)


def test_the_probe_on_a_film_is_seen_with_its_film_and_conductance(labflow_sim_lab):
    lab, address = labflow_sim_lab.lab, labflow_sim_lab.addresses["camera"]

    async def look(film_id: str, dz_mm: float) -> contact.ProbeContact:
        _put_probe(lab, film_id, dz_mm)
        return contact.probe_contact(address)

    up = labflow_sim_lab.call(lambda: look("C4", 1.0))
    assert (up.touching, up.film, up.pressed_mm, up.g_dark_S) == (False, None, 0.0, 0.0)
    a1 = labflow_sim_lab.call(lambda: look("A1", -0.1))
    e7 = labflow_sim_lab.call(lambda: look("E7", -0.1))
    assert (a1.touching, a1.film, e7.film) == (True, "A1", "E7")
    assert a1.pressed_mm == pytest.approx(0.1, abs=0.02)
    assert 0 < a1.g_dark_S < e7.g_dark_S  # E7 is iodide-rich: it conducts more
    assert a1.metadata["composition"] < e7.metadata["composition"]


def test_a_lab_that_is_not_open_is_one_clear_line(labflow_sim_lab):
    async def ask():
        return contact.probe_contact("sim://nowhere")

    with pytest.raises(UsageError, match="no open simulated lab has the address 'sim://nowhere'"):
        labflow_sim_lab.call(ask)
