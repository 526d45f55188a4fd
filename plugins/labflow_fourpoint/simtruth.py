"""``sim-truth``: films for SIMULATION ONLY, read from the simulator's slide.

It takes no image: it returns the simulated slide's exact film polygons (robot frame), so
measurement recipes can run before vision exists, and tests can score vision against it. It is
not a segmenter (a segmenter finds films in a camera frame, ``labflow.protocols.Segmenter``);
the ``hand-poses`` stage is what uses it. On a real bench there is no truth to read: binding
it to anything but a simulated lab fails.
"""

from __future__ import annotations

from typing import Any

from labflow.protocols import Film


class SimTruthFilms:
    """``bind(lab)`` to an in-process simulated lab (anything with a ``slide``), then
    ``films()`` returns that slide's films."""

    simulation_only = True

    def __init__(self) -> None:
        self.lab: Any = None

    def bind(self, lab: Any) -> None:
        if getattr(lab, "slide", None) is None or not hasattr(lab.slide, "film_set"):
            raise ValueError(
                "sim-truth is simulation-only: bind it to an in-process simulated lab "
                "(a 'sim-lab' device), not to real hardware"
            )
        self.lab = lab

    def films(self) -> list[Film]:
        if self.lab is None:
            raise ValueError("sim-truth has no simulated lab bound (give the stage a 'lab')")
        return list(self.lab.slide.film_set().films)
