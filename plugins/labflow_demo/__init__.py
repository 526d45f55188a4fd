"""A toy lab for trying the engine and store without any hardware or simulator.

A positioner, a meter with modelled latency, an end effector that averages a few readings, and
a source stage that lays out circular films on the recipe's grid with fixed contact poses.
"""

from __future__ import annotations

from labflow import hookimpl
from labflow_demo.devices import DemoMeter, DemoStage
from labflow_demo.effector import DemoProbe
from labflow_demo.targets import DemoTargets


@hookimpl
def labflow_register_devices() -> dict:
    return {"demo-meter": DemoMeter, "demo-stage": DemoStage}


@hookimpl
def labflow_register_end_effectors() -> dict:
    return {"demo-probe": DemoProbe}


@hookimpl
def labflow_register_stages() -> dict:
    return {"demo-targets": DemoTargets}


@hookimpl
def labflow_register_benchmarks() -> dict:
    from labflow_demo.bench import benchmarks

    return benchmarks()
