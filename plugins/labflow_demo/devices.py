"""Toy devices: their only job is to take modelled time, on the shared clock."""

from __future__ import annotations

import math

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from labflow import clock
from labflow.geometry import Pose
from labflow.kinematics import AxisLimits, MotionModel


class MeterParams(BaseModel):
    model_config = ConfigDict(extra="forbid")
    latency_s: float = Field(0.2, ge=0, description="modelled seconds per reading")
    noise: float = Field(0.01, ge=0, description="relative noise of a reading")
    seed: int = 0


class DemoMeter:
    """Reads a smooth field f(x, y) at the stage's position, with noise and latency."""

    Params = MeterParams

    def __init__(self, latency_s: float = 0.2, noise: float = 0.01, seed: int = 0) -> None:
        self.latency_s, self.noise = latency_s, noise
        self.rng = np.random.default_rng(seed)

    @staticmethod
    def estimate_read_s(params: MeterParams) -> float:
        """Modelled seconds per reading (for dry runs)."""
        return params.latency_s

    @staticmethod
    def field(x: float, y: float) -> float:
        return 1.0 + 0.5 * math.sin(x / 15.0) * math.cos(y / 11.0)

    async def read(self, x: float, y: float) -> float:
        await clock.get().sleep(self.latency_s)
        return self.field(x, y) * (1.0 + self.noise * float(self.rng.standard_normal()))


class StageParams(BaseModel):
    model_config = ConfigDict(extra="forbid")
    speed_mm_s: float = Field(100.0, gt=0)
    accel_mm_s2: float = Field(500.0, gt=0)
    yaw_speed_deg_s: float = Field(90.0, gt=0)
    yaw_accel_deg_s2: float = Field(360.0, gt=0)


class DemoStage:
    """An XY/yaw positioner whose moves take trapezoidal time."""

    Params = StageParams

    def __init__(
        self,
        speed_mm_s: float = 100.0,
        accel_mm_s2: float = 500.0,
        yaw_speed_deg_s: float = 90.0,
        yaw_accel_deg_s2: float = 360.0,
    ) -> None:
        self.model = _model(speed_mm_s, accel_mm_s2, yaw_speed_deg_s, yaw_accel_deg_s2)
        self.pose = Pose(0.0, 0.0, 0.0)
        self.moves = 0

    @staticmethod
    def estimate_move_s(params: StageParams, a: Pose, b: Pose) -> float:
        """Modelled seconds for a move from ``a`` to ``b`` (for dry runs)."""
        model = _model(params.speed_mm_s, params.accel_mm_s2, params.yaw_speed_deg_s,
                       params.yaw_accel_deg_s2)
        return model.move_time(a, b)

    async def home(self) -> None:
        await self.move_to(Pose(0.0, 0.0, 0.0))

    async def move_to(self, pose: Pose) -> None:
        await clock.get().sleep(self.model.move_time(self.pose, pose))
        self.pose = pose
        self.moves += 1

    async def position(self) -> Pose:
        return self.pose

    async def stop(self) -> None:
        return None


def _model(speed: float, accel: float, yaw_speed: float, yaw_accel: float) -> MotionModel:
    return MotionModel(xy=AxisLimits(speed, accel), yaw=AxisLimits(yaw_speed, yaw_accel))
