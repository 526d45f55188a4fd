"""Pose predictors: the self-supervised spatially differentiable CNN and its kin.

Registers the ``sdcnn`` (default), ``refine`` and ``random-search`` pose predictors, the
paper's architecture ``sdcnn-paper`` and the equal-budget comparison's networks (``sdcnn-equal``
and the supervised baselines ``mse``, ``mae``, ``huber``, ``poisson``, ``wing``, ``berhu``,
``barron``), the
``labflow poses`` and ``labflow train`` commands, the ``predict_poses`` stage and the
``labflow bench poses`` benchmark. Torch and OpenCV load only when one of them is used.
"""

from __future__ import annotations

import os
from collections.abc import Callable
from typing import Any

from labflow import hookimpl

from .params import PaperParams, RandomSearchParams, RefineParams, SdcnnParams

# Torch's OpenMP threads spin while they wait for each other, and on a loaded machine the
# spinning one holds the core the other needs: on the shared 2-core host, two threads ran the
# network several times slower than one (docs/benchmarks.md, "Pose predictors"). Waiting
# asleep costs microseconds per layer when the machine is quiet. OpenMP reads the policy once,
# when torch loads, so it is set here, before any predictor imports torch; a value already in
# the environment wins, and ``OMP_POLICY_DEFAULTED`` says whether this module set it.
OMP_POLICY_DEFAULTED = "OMP_WAIT_POLICY" not in os.environ
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")


def _lazy(class_name: str, params: type, **fixed: Any) -> Callable[..., Any]:
    """A factory that imports the predictor module (torch, cv2) only when called."""

    def factory(**kwargs: Any) -> Any:
        from . import predictors

        return getattr(predictors, class_name)(**fixed, **kwargs)

    factory.Params = params  # type: ignore[attr-defined]
    factory.__name__ = class_name
    factory.__doc__ = f"Build a {class_name}."
    return factory


# The equal-budget comparison (docs/benchmarks.md): the SDCNN trained at k = 3 beside the
# seven supervised baselines, all of the default architecture.
COMPARISON = ("sdcnn-equal", "mse", "mae", "huber", "poisson", "wing", "berhu", "barron")


@hookimpl
def labflow_register_pose_predictors() -> dict[str, Callable[..., Any]]:
    return {
        "sdcnn": _lazy("SdcnnPredictor", SdcnnParams),
        "refine": _lazy("RefinePredictor", RefineParams),
        "random-search": _lazy("RandomSearchPredictor", RandomSearchParams),
        "sdcnn-paper": _lazy("PaperPredictor", PaperParams),
        **{name: _lazy("ComparisonPredictor", SdcnnParams, name=name) for name in COMPARISON},
    }


@hookimpl
def labflow_register_commands() -> dict[str, Any]:
    from .commands import PosesCommand, TrainCommand

    return {"poses": PosesCommand(), "train": TrainCommand()}


@hookimpl
def labflow_register_benchmarks() -> dict[str, Any]:
    from .bench import benchmarks

    return benchmarks()


@hookimpl
def labflow_register_stages() -> dict[str, Any]:
    from .stage import PredictPosesStage

    return {"predict_poses": PredictPosesStage}
