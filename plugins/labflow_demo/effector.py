"""A toy end effector: move, take a few readings, report their mean.

It reads in place, without touching down (``touches_down = False``): the measure stage has
already judged each pose with the effector's contact rules.
"""

from __future__ import annotations

from typing import Any, Protocol, runtime_checkable

import numpy as np
from pydantic import Field

from labflow.effector import ContactEffector, ContactParams, Lap, device_estimate
from labflow.geometry import Pose
from labflow.protocols import (
    ArraySpec,
    Contact,
    FieldSpec,
    Film,
    Measurement,
    MeasurementSchema,
    Motion,
)


@runtime_checkable
class PointMeter(Protocol):
    """Reads one value at a position of the stage."""

    async def read(self, x: float, y: float) -> float: ...


class ProbeParams(ContactParams):
    samples: int = Field(5, ge=1, le=1000, description="readings averaged per contact")
    contact_mm: float = Field(1.0, gt=0, description="length of the toy contact segment")
    yaw_max_deg: float = 180.0


class DemoProbe(ContactEffector):
    """Declares one array (the raw readings) and two fields (their mean and spread)."""

    name = "demo-probe"
    Params = ProbeParams
    roles = {"meter": PointMeter, "stage": Motion}
    motion_role = "stage"
    touches_down = False
    typical_move = (Pose(0, 0, 0), Pose(3.0, 0, 60.0))  # as between neighbouring demo poses
    schema = MeasurementSchema(
        fields={
            "reading": FieldSpec("float", "a.u.", "mean of the readings"),
            "spread": FieldSpec("float", "a.u.", "standard deviation of the readings"),
        },
        arrays={"samples": ArraySpec("a.u.", "every reading at this contact")},
    )

    def __init__(self, devices: dict[str, Any], **params: Any) -> None:
        super().__init__(devices, **params)
        self.meter, self.stage = devices["meter"], devices["stage"]
        self.samples = self.p.samples
        self.safe_calls = 0

    @classmethod
    def estimate_in_contact_s(cls, graph: Any, params: Any) -> float | None:
        """The readings, at the meter's own time per reading."""
        reading = device_estimate(graph, "meter", "estimate_read_s")
        return None if reading is None else params.samples * reading

    async def in_contact(self, film: Film, pose: Pose, contact: Contact, lap: Lap) -> Any:
        return np.array([await self.meter.read(pose.x, pose.y) for _ in range(self.samples)])

    def result(self, film: Film, index: int, pose: Pose, contact: Contact,
               readings: Any) -> Measurement:
        return Measurement(
            film=film.id,
            pose_index=index,
            pose=pose,
            status="measured",
            valid=True,
            fields={"reading": float(readings.mean()), "spread": float(readings.std())},
            arrays={"samples": readings},
        )

    async def make_safe(self) -> None:
        self.safe_calls += 1
        await self.stage.stop()
