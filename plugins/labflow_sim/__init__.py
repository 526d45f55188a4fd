"""The simulated lab: slide physics, camera and calibration fixtures.

Modules: ``slide`` (the slide model and its fast physics queries), ``films``/``outline``/
``maps`` (what a film is, its shape, its rasterised fields), ``truth`` (dump and event log),
``head`` (where the probe's tips land), ``camera`` (lens and pose), ``render`` (image
formation and looks), ``fixtures`` (checkerboards, point pairs), ``cli`` (``labflow sim``).
"""

from __future__ import annotations

from labflow import hookimpl


@hookimpl
def labflow_register_commands() -> dict:
    from labflow_sim.cli import SimCommand

    return {"sim": SimCommand()}


@hookimpl
def labflow_register_benchmarks() -> dict:
    from labflow_sim.bench import SimBenchmark

    return {"sim": SimBenchmark()}
