"""The simulated lab: slide physics, camera, calibration fixtures and wire-level devices.

Modules: ``slide`` (the slide model and its fast physics queries), ``films``/``outline``/
``maps`` (what a film is, its shape, its rasterised fields), ``truth`` (dump and event log),
``head`` (where the probe's tips land), ``camera`` (lens and pose), ``render`` (image
formation and looks), ``fixtures`` (checkerboards, point pairs), ``cli`` (``labflow sim``).

Part 2, the devices: ``wire`` (ptys with line faults), ``faults`` (the faults section),
``gantry`` (motion and contact), ``marlin`` (the G-code firmware), ``scpi`` and ``keithley``
(the source meter over TCP: ``server``, ``commands``, ``physics``), ``leds`` (the LED board),
``gauge`` (the profilometer), ``lab`` (all of it as the ``sim-lab`` device) and ``serve``
(``labflow sim serve``). ``bench``: ``labflow bench sim`` and ``labflow bench sim-wire``.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from labflow import hookimpl


@hookimpl
def labflow_register_devices() -> dict:
    from labflow_sim.lab import SimCameraDevice, make_lab

    return {"sim-lab": make_lab, "sim-camera": SimCameraDevice}


@hookimpl
def labflow_run_started(run: Any) -> None:
    """A run's simulated labs keep their truth in its directory too, as ``sim-truth/``."""
    from labflow_sim.lab import open_labs

    for lab in open_labs():
        lab.keep_truth_in(Path(run.run_dir) / "sim-truth")


@hookimpl
def labflow_measurement_stored(run: Any, measurement: Any) -> None:
    """Name the touchdowns' truth by the measurement made there (``contacts.jsonl``)."""
    from labflow_sim.lab import open_labs

    for lab in open_labs():
        lab.measured(measurement.film, measurement.pose_index, measurement.pose)


@hookimpl
def labflow_register_commands() -> dict:
    from labflow_sim.cli import SimCommand

    return {"sim": SimCommand()}


@hookimpl
def labflow_register_benchmarks() -> dict:
    from labflow_sim.bench import benchmarks

    return benchmarks()
