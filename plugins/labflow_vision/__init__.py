"""Vision: camera calibration, rectification to the robot frame, film segmentation.

Modules: ``calibration`` (intrinsics, homography, saved files), ``mesh`` (the residual
correction), ``pairs`` (taught point pairs), ``rectify`` (pixel maps, rectified images),
``segment`` (the classical segmenter), ``films`` (films, regions and crops in mm), ``layout``
(films to the recipe's drop positions), ``pipeline`` (image to named films), ``camera``
(OpenCV cameras), ``registration`` (a slide's motion onto the bed), ``stages`` (capture,
rectify, segment, register), ``cli`` and ``bench``.

Segmenters are a plugin kind: ``factory(**params)`` returns a ``labflow.protocols.Segmenter``,
``find(image: BGR uint8 array, px_per_mm: float) -> labflow.segmentation.Segmentation``
(types in the core, so a segmenter plugin needs nothing from this one). Everything after
that (films in mm, crops, layout names) is shared, so a learned segmenter only has to find
masks; it should load user-supplied weights, since nothing is downloaded at run time.
"""

from __future__ import annotations

from labflow import hookimpl


@hookimpl
def labflow_register_segmenters() -> dict:
    from labflow_vision.segment import ClassicalSegmenter

    return {"classical": ClassicalSegmenter}


@hookimpl
def labflow_register_devices() -> dict:
    from labflow_vision.camera import OpenCVCamera

    return {"opencv-camera": OpenCVCamera}


@hookimpl
def labflow_register_stages() -> dict:
    from labflow_vision.stages import (
        CalibrateStage,
        CaptureStage,
        RectifyStage,
        RegisterStage,
        SegmentStage,
    )

    return {"capture": CaptureStage, "calibrate": CalibrateStage, "rectify": RectifyStage,
            "segment": SegmentStage, "register": RegisterStage}


@hookimpl
def labflow_register_commands() -> dict:
    from labflow_vision.cli import CalibrateCommand, SegmentCommand

    return {"calibrate": CalibrateCommand(), "segment": SegmentCommand()}


@hookimpl
def labflow_register_benchmarks() -> dict:
    from labflow_vision.bench import benchmarks

    return benchmarks()
