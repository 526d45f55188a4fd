"""A toy end effector: move, take a few readings, report their mean."""

from __future__ import annotations

from typing import Any

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from labflow.geometry import ContactRules, Pose
from labflow.kinematics import AxisLimits, MotionModel
from labflow.protocols import ArraySpec, FieldSpec, Film, Measurement, MeasurementSchema
from labflow_demo.devices import MeterParams, StageParams


class ProbeParams(BaseModel):
    model_config = ConfigDict(extra="forbid")
    samples: int = Field(5, ge=1, le=1000, description="readings averaged per contact")
    contact_mm: float = Field(1.0, gt=0, description="length of the toy contact segment")


class DemoProbe:
    """Declares one array (the raw readings) and two fields (their mean and spread)."""

    Params = ProbeParams
    schema = MeasurementSchema(
        fields={
            "reading": FieldSpec("float", "a.u.", "mean of the readings"),
            "spread": FieldSpec("float", "a.u.", "standard deviation of the readings"),
        },
        arrays={"samples": ArraySpec("a.u.", "every reading at this contact")},
    )

    def __init__(self, devices: dict[str, Any], samples: int = 5, contact_mm: float = 1.0):
        try:
            self.meter, self.stage = devices["meter"], devices["stage"]
        except KeyError as missing:
            raise ValueError(f"demo-probe needs a device for role {missing}") from None
        self.samples = samples
        self.rules = ContactRules(probe_length=contact_mm, yaw_max_deg=180.0)
        self.safe_calls = 0

    @staticmethod
    def estimate_contact_s(graph: Any) -> float:
        """Modelled seconds per contact for dry-run estimates: the readings plus a typical
        short move (3 mm with a 60 degree turn, as between neighbouring demo poses)."""
        recipe = graph.recipe
        p = ProbeParams.model_validate(recipe.effector.params)
        meter = recipe.devices[recipe.effector.devices["meter"]]
        latency = MeterParams.model_validate(meter.params).latency_s
        stage = recipe.devices[recipe.effector.devices["stage"]]
        sp = StageParams.model_validate(stage.params)
        model = MotionModel(
            xy=AxisLimits(sp.speed_mm_s, sp.accel_mm_s2),
            yaw=AxisLimits(sp.yaw_speed_deg_s, sp.yaw_accel_deg_s2),
        )
        move = model.move_time(Pose(0, 0, 0), Pose(3.0, 0, 60.0))
        return p.samples * latency + move

    async def measure(self, film: Film, pose: Pose, index: int) -> Measurement:
        await self.stage.move_to(pose)
        values = np.array([await self.meter.read(pose.x, pose.y) for _ in range(self.samples)])
        return Measurement(
            film=film.id,
            pose_index=index,
            pose=pose,
            status="measured",
            valid=True,
            fields={"reading": float(values.mean()), "spread": float(values.std())},
            arrays={"samples": values},
        )

    async def make_safe(self) -> None:
        self.safe_calls += 1
        await self.stage.stop()
