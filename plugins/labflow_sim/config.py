"""The simulated lab's configuration file: one YAML mapping, each section optional.

    slide:  {seed: 3, rows: 5, cols: 7, pitch_mm: 10, missing: [[0, 2]]}
    camera: {noise_sigma: 1.5, tilt_deg: [1.0, -0.5]}
    look:   dim            # a preset name (render.LOOKS), "random", or a mapping of Look fields
    head:   {r0_mm: 25.0, probe_mm: 4.5}
    marlin: {planner_blocks: 4, z: {speed: 10, accel: 100}}      # marlin.MarlinConfig
    keithley: {model: "2400", message_s: 0.002}                 # keithley.KeithleyConfig
    leds:   {channels: 4, tau_s: 0.2}                           # leds.LedConfig
    profilometer: {range_mm: 1.0}                               # gauge.GaugeConfig
    faults: {rates: {marlin: {corrupt: 0.01}},                  # faults.FaultsConfig
             events: [{device: marlin, kind: disconnect, at_s: 60, duration_s: 2}]}
    bench:  realistic      # or ideal, or {preset: ideal, arm_length_error_mm: 0.4} (realism)
    iv:     {nonlinear_share: 0.2, hysteretic_share: 0.2}     # ivlaw.IvConfig (all ohmic)
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator

from labflow_sim.camera import CameraConfig
from labflow_sim.faults import FaultsConfig
from labflow_sim.gauge import GaugeConfig
from labflow_sim.ivlaw import IvConfig
from labflow_sim.keithley import KeithleyConfig
from labflow_sim.leds import LedConfig
from labflow_sim.marlin import MarlinConfig
from labflow_sim.realism import BenchConfig, BenchErrors
from labflow_sim.render import LOOKS, Look, random_look
from labflow_sim.slide import SlideConfig


class HeadConfig(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)

    r0_mm: float = Field(25.0, ge=0, description="pivot to contact point")
    probe_mm: float = Field(4.5, gt=0, description="outer tip to outer tip")


class SimConfig(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)

    slide: SlideConfig = Field(default_factory=SlideConfig)
    camera: CameraConfig = Field(default_factory=CameraConfig)
    look: str | Look = "default"
    head: HeadConfig = Field(default_factory=HeadConfig)
    marlin: MarlinConfig = Field(default_factory=MarlinConfig)
    keithley: KeithleyConfig = Field(default_factory=KeithleyConfig)
    leds: LedConfig = Field(default_factory=LedConfig)
    profilometer: GaugeConfig = Field(default_factory=GaugeConfig)
    faults: FaultsConfig = Field(default_factory=FaultsConfig)
    bench: BenchConfig = Field(
        default_factory=BenchConfig, description="a real bench's errors (realistic), none "
        "(ideal), or {preset: ..., <error>: value} with per-error overrides")
    iv: IvConfig = Field(default_factory=IvConfig, description="films that are not ohmic "
                         "(nonlinear, hysteretic); none by default")

    @field_validator("look")
    @classmethod
    def _look_ok(cls, v: str | Look) -> str | Look:
        if isinstance(v, str) and v != "random" and v not in LOOKS:
            raise ValueError(f"unknown look '{v}' (known: {', '.join(LOOKS)}, random)")
        return v

    def resolve_look(self, seed: int) -> Look:
        """The Look itself: a preset, the given fields, or one drawn from ``seed``."""
        if isinstance(self.look, Look):
            return self.look
        if self.look == "random":
            return random_look(np.random.default_rng([seed, 0x100C]))
        return LOOKS[self.look]

    def resolve_bench(self, seed: int, events_seed: int | None = None) -> BenchErrors:
        """The bench's errors, drawn for lab ``seed`` where the preset draws them (its
        events from ``events_seed``, else ``seed``)."""
        return self.bench.draw(seed, events_seed)


def load_sim_config(path: str | Path) -> SimConfig:
    """Read a config file; any problem is a ``ValueError`` naming the file, line and field."""
    from labflow import yamlsafe

    try:
        data, lines = yamlsafe.load_file(path)
    except yamlsafe.YamlError as exc:
        where = f":{exc.line}" if exc.line else ""
        raise ValueError(f"{path}{where}: {exc.message}") from None
    if data is None:
        data = {}
    if not isinstance(data, dict):
        raise ValueError(f"{path}: a simulator config is a mapping of sections")
    try:
        return SimConfig.model_validate(data)
    except ValidationError as exc:
        err = exc.errors()[0]
        loc = tuple(err["loc"])
        field = ".".join(str(p) for p in loc) or "(top)"
        line = next((lines[loc[:k]] for k in range(len(loc), 0, -1) if loc[:k] in lines), None)
        where = f":{line}" if line else ""
        raise ValueError(f"{path}{where}: {field}: {err['msg']}") from None
