"""Rectification: camera images and pixel coordinates to the robot frame and back.

A rectified image's pixel grid is a :class:`~labflow.geometry.PixelFrame` on the robot frame,
at a chosen mm per pixel: robot X runs along image x and robot Y along image y, so an angle in
the rectified image is a robot yaw (DESIGN.md section 5). The pixel maps are computed once per
:class:`Rectifier`; rectifying a frame is then one ``cv2.remap``.

A *pixel map* is anything with ``to_mm(px)`` and ``to_px(mm)`` on (..., 2) arrays: a
``PixelFrame`` or a :class:`~labflow_vision.calibration.Calibration`.
"""

from __future__ import annotations

import math
from typing import Protocol

import numpy as np

from labflow.errors import UsageError
from labflow.geometry import PixelFrame
from labflow.protocols import Image

NODE_STEP = 16  # the mapping is evaluated exactly every this many pixels, bilinear between
MAX_SIDE_PX = 20000


class PixelMap(Protocol):
    def to_mm(self, px: np.ndarray) -> np.ndarray: ...
    def to_px(self, mm: np.ndarray) -> np.ndarray: ...


def local_scale(pixel_map: PixelMap, shape: tuple[int, ...]) -> float:
    """mm per pixel at the image's centre (the mean of the two axes)."""
    c = np.array([shape[1] / 2, shape[0] / 2])
    pts = pixel_map.to_mm(np.array([c, c + [1.0, 0.0], c + [0.0, 1.0]]))
    return float(0.5 * (np.linalg.norm(pts[1] - pts[0]) + np.linalg.norm(pts[2] - pts[0])))


def grid_to_px(pixel_map: PixelMap, frame: PixelFrame, shape: tuple[int, int],
               step: int = NODE_STEP) -> tuple[np.ndarray, np.ndarray]:
    """Image pixel coordinates (map_x, map_y; float32) of every pixel of a grid in mm.

    The mapping is smooth, so it is evaluated exactly on nodes every ``step`` pixels and
    interpolated bilinearly in between (with OpenCV: no BLAS threads on a shared machine).
    """
    import cv2

    h, w = shape
    nu = np.arange(0, w - 1 + step, step, dtype=float)
    nv = np.arange(0, h - 1 + step, step, dtype=float)
    uu, vv = np.meshgrid(nu, nv)
    nodes = pixel_map.to_px(frame.to_mm(np.stack([uu, vv], axis=-1))).astype(np.float32)
    qx = np.broadcast_to(np.arange(w, dtype=np.float32) / step, (h, w))
    qy = np.broadcast_to((np.arange(h, dtype=np.float32) / step)[:, None], (h, w))
    dense = cv2.remap(nodes, np.ascontiguousarray(qx), np.ascontiguousarray(qy),
                      cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    return dense[..., 0], dense[..., 1]


class Rectifier:
    """Resamples camera frames onto a robot-frame grid of ``mm_per_px``.

    ``bounds_mm`` = (x0, y0, x1, y1) is the robot-frame box to keep; by default the whole
    field the camera sees (areas outside the image come out black).
    """

    def __init__(self, calibration: PixelMap, mm_per_px: float = 0.05,
                 bounds_mm: tuple[float, float, float, float] | None = None) -> None:
        if not (math.isfinite(mm_per_px) and mm_per_px > 0):
            raise UsageError(f"mm per pixel must be a positive number, not {mm_per_px}")
        if bounds_mm is None:
            field = getattr(calibration, "field_mm", None)
            if field is None:
                raise UsageError("rectifying needs bounds_mm for this pixel map")
            bounds_mm = field()
        x0, y0, x1, y1 = (float(v) for v in bounds_mm)
        if not (x1 > x0 and y1 > y0):
            raise UsageError(f"rectified bounds {bounds_mm} are empty")
        w = int(math.floor((x1 - x0) / mm_per_px)) + 1
        h = int(math.floor((y1 - y0) / mm_per_px)) + 1
        if max(w, h) > MAX_SIDE_PX:
            raise UsageError(f"a rectified image of {w}x{h} px is too large: raise mm per "
                             "pixel or narrow the bounds")
        self.calibration = calibration
        self.frame = PixelFrame((x0, y0), float(mm_per_px))
        self.shape = (h, w)
        self._maps: tuple[np.ndarray, np.ndarray] | None = None

    @property
    def mm_per_px(self) -> float:
        return self.frame.mm_per_px

    def maps(self) -> tuple[np.ndarray, np.ndarray]:
        """Camera-pixel coordinates of every rectified pixel (computed once)."""
        import cv2

        if self._maps is None:
            mx, my = grid_to_px(self.calibration, self.frame, self.shape)
            self._maps = cv2.convertMaps(mx, my, cv2.CV_16SC2)  # fixed point: 2x faster remap
        return self._maps

    def rectify(self, pixels: np.ndarray, interpolation: int | None = None) -> np.ndarray:
        """A camera frame resampled onto the robot-frame grid."""
        import cv2

        m1, m2 = self.maps()
        flags = cv2.INTER_LINEAR if interpolation is None else interpolation
        return cv2.remap(pixels, m1, m2, flags, borderMode=cv2.BORDER_CONSTANT, borderValue=0)

    def rectify_image(self, image: Image) -> Image:
        """A core :class:`Image` whose ``frame`` maps its pixels to robot mm."""
        meta = {**image.metadata, "rectified_mm_per_px": self.mm_per_px}
        return Image(self.rectify(image.pixels), self.frame, meta)

    # --- coordinates ----------------------------------------------------------------------

    def to_rectified(self, px: np.ndarray) -> np.ndarray:
        """Camera pixels (..., 2) -> rectified pixels."""
        return self.frame.to_px(self.calibration.to_mm(px))

    def to_camera(self, px: np.ndarray) -> np.ndarray:
        """Rectified pixels (..., 2) -> camera pixels."""
        return self.calibration.to_px(self.frame.to_mm(px))
