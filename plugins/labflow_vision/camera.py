"""A real camera through OpenCV ``VideoCapture``: a device index, a video file or a stream URL.

* Exposure and white balance are locked (auto off) where the backend allows it, so frames of
  one slide, and of successive slides, are lit alike; what could not be locked is reported in
  ``locked`` and logged, never silently assumed.
* A few frames are discarded after opening (auto-exposure settling, stale driver buffers),
  then ``frames`` consecutive frames are averaged per capture: sensor noise falls by the
  square root of their number.
* A video file loops, so a recorded session serves as a repeatable camera for tests.
* ``VideoCapture`` blocks, so it runs on this device's own executor thread (one per device).
"""

from __future__ import annotations

import asyncio
import logging
from concurrent.futures import ThreadPoolExecutor
from typing import Any

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from labflow.errors import UsageError

log = logging.getLogger("labflow.vision.camera")


class CameraParams(BaseModel):
    model_config = ConfigDict(extra="forbid")
    source: int | str = Field(0, description="device index, video file or stream URL")
    frames: int = Field(4, ge=1, le=256, description="frames averaged per capture")
    warmup: int = Field(3, ge=0, le=1000, description="frames discarded after opening")
    width: int | None = Field(None, ge=16, description="requested frame width, px")
    height: int | None = Field(None, ge=16, description="requested frame height, px")
    exposure: float | None = Field(None, description="manual exposure, in the backend's units")
    white_balance_k: float | None = Field(None, gt=0, description="manual white balance, K")
    lock: bool = Field(True, description="turn auto exposure and auto white balance off")


class OpenCVCamera:
    """The ``Camera`` protocol over ``cv2.VideoCapture`` (see the module doc)."""

    Params = CameraParams

    def __init__(self, **params: Any) -> None:
        self.params = CameraParams.model_validate(params)
        self.locked: dict[str, bool] = {}
        self._cap: Any = None
        self._pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="camera")

    async def _call(self, fn: Any, *args: Any) -> Any:
        return await asyncio.get_running_loop().run_in_executor(self._pool, fn, *args)

    async def open(self) -> None:
        await self._call(self._open)

    async def capture(self) -> np.ndarray:
        """The mean of ``frames`` consecutive frames, BGR uint8."""
        return await self._call(self._capture)

    async def close(self) -> None:
        await self._call(self._close)
        self._pool.shutdown(wait=False)

    # --- on the device thread -------------------------------------------------------------

    def _open(self) -> None:
        import cv2

        p = self.params
        source = p.source
        if isinstance(source, str) and source.isdigit():
            source = int(source)
        cap = cv2.VideoCapture(source)
        if not cap.isOpened():
            cap.release()
            what = f"camera {source}" if isinstance(source, int) else f"video '{source}'"
            raise UsageError(f"cannot open {what} with OpenCV")
        self._cap = cap
        self._is_file = not isinstance(source, int) and cap.get(cv2.CAP_PROP_FRAME_COUNT) > 0
        if p.width:
            cap.set(cv2.CAP_PROP_FRAME_WIDTH, p.width)
        if p.height:
            cap.set(cv2.CAP_PROP_FRAME_HEIGHT, p.height)
        if p.lock:
            self._lock(cap)
        for _ in range(p.warmup):
            self._read()

    def _lock(self, cap: Any) -> None:
        import cv2

        p = self.params
        # V4L2 reads 0.25 as "manual"; other backends take 0. Either succeeding is a lock.
        exposure = cap.set(cv2.CAP_PROP_AUTO_EXPOSURE, 0.25) or cap.set(
            cv2.CAP_PROP_AUTO_EXPOSURE, 0)
        if p.exposure is not None:
            exposure = cap.set(cv2.CAP_PROP_EXPOSURE, p.exposure) and exposure
        balance = cap.set(cv2.CAP_PROP_AUTO_WB, 0)
        if p.white_balance_k is not None:
            balance = cap.set(cv2.CAP_PROP_WB_TEMPERATURE, p.white_balance_k) and balance
        self.locked = {"exposure": bool(exposure), "white_balance": bool(balance)}
        loose = [k.replace("_", " ") for k, ok in self.locked.items() if not ok]
        if loose and not self._is_file:
            log.warning("camera %s: the backend cannot lock %s", p.source, " or ".join(loose))

    def _read(self) -> np.ndarray:
        import cv2

        ok, frame = self._cap.read()
        if not ok and self._is_file:  # a recorded session loops
            self._cap.set(cv2.CAP_PROP_POS_FRAMES, 0)
            ok, frame = self._cap.read()
        if not ok or frame is None:
            raise UsageError(f"camera {self.params.source}: no frame (unplugged or ended?)")
        if frame.ndim == 2:
            frame = cv2.cvtColor(frame, cv2.COLOR_GRAY2BGR)
        return frame

    def _capture(self) -> np.ndarray:
        if self._cap is None:
            self._open()
        first = self._read()
        total = first.astype(np.float32)
        for _ in range(self.params.frames - 1):
            frame = self._read()
            if frame.shape != first.shape:
                raise UsageError(f"camera {self.params.source}: frame size changed mid-capture")
            total += frame
        return np.clip(np.rint(total / self.params.frames), 0, 255).astype(np.uint8)

    def _close(self) -> None:
        if self._cap is not None:
            self._cap.release()
            self._cap = None
