"""Generic pipeline stages that work with any end effector, and the operator slide handler."""

from __future__ import annotations

from labflow import hookimpl
from labflow_stages.load_slide import LoadSlideStage
from labflow_stages.measure import MeasureStage
from labflow_stages.operator import OperatorSlides


@hookimpl
def labflow_register_stages() -> dict:
    return {"measure": MeasureStage, "load_slide": LoadSlideStage}


@hookimpl
def labflow_register_devices() -> dict:
    return {"operator-slides": OperatorSlides}
