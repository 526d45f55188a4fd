"""Generic pipeline stages that work with any end effector."""

from __future__ import annotations

from labflow import hookimpl
from labflow_stages.measure import MeasureStage


@hookimpl
def labflow_register_stages() -> dict:
    return {"measure": MeasureStage}
