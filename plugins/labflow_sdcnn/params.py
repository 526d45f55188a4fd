"""Parameters of the pose predictors (pydantic, for recipes) and of training; light to import."""

from __future__ import annotations

from dataclasses import dataclass, field

from pydantic import BaseModel, ConfigDict, Field

MODEL_MM_PER_PX = 0.117  # the predictors' crop: 200 x 200 px at 0.117 mm/px (DESIGN.md 5)
MODEL_CROP_PX = 200


class PredictorParams(BaseModel):
    """Scale and contact rules shared by every predictor (mm and degrees)."""

    model_config = ConfigDict(extra="forbid")
    mm_per_px: float = Field(MODEL_MM_PER_PX, gt=0)
    probe_mm: float = Field(4.5, gt=0)
    edge_clearance_mm: float = Field(0.5, ge=0)
    min_separation_mm: float = Field(0.5, ge=0)
    yaw_min_deg: float = 0.0
    yaw_max_deg: float = 44.0


class SdcnnParams(PredictorParams):
    weights: str | None = Field(None, description="weights file; default: the shipped one")


class PaperParams(SdcnnParams):
    seed: int = Field(0, description="seed of the random weights when no weights file is given")


class RandomSearchParams(PredictorParams):
    n: int = Field(100, ge=1, description="random pose sets per film")
    seed: int = 0


class RefineParams(SdcnnParams):
    steps: int = Field(20, ge=0, description="gradient steps on the loss per film")
    lr: float = Field(0.3, gt=0, description="step size, canonical px (and deg)")


@dataclass
class TrainConfig:
    images: int = 8500  # the paper's count, with its 80/20 split
    val_split: float = 0.2
    epochs: int = 60
    batch: int = 64
    lr: float = 2e-3
    weight_decay: float = 1e-4
    patience: int = 8  # epochs without a better validation loss before stopping
    seed: int = 0
    threads: int = 2
    widths: tuple[int, int, int] = (16, 32, 48)
    hidden: int = 128
    val_films: int = 300  # validation films scored with the core check each epoch
    max_minutes: float | None = None
    mm_per_px: float = 0.117
    arch: str = "sdcnn"  # a key of network.ARCHS
    arch_options: dict = field(default_factory=dict)  # its layer sizes, where not the defaults
    objective: str = "sdcnn"  # the spatially differentiable loss, or a supervised loss's name
    k: int | None = None  # train one k only (the paper's way); None: every k from 1 to 6
    label_n: int = 100  # random pose sets per film for the supervised labels
