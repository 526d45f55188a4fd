"""The camera over the probe bed: the slide where the exchange really put it, and overlays.

The imaging station's camera (:class:`~labflow_sim.render.SimCamera`) sees a presented slide
where it was imaged. The bed camera is the same camera model on the same mount over the
bed, so one calibration serves both; it sees the loaded slide rotated and shifted by its
exchange (``realism.Exchange``), which is what a second look after an exchange must find.
Anything else on the bed that the camera can see (the probe tips, a fiducial) is drawn by an
overlay: ``overlays`` are callables ``overlay(scene, camera)`` that paint on the noiseless
scene (H, W, 3 display RGB, float32) before light, dust and sensor noise.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from labflow_sim.camera import CameraConfig
from labflow_sim.realism import Exchange
from labflow_sim.render import Look, SimCamera
from labflow_sim.slide import Slide

Overlay = Callable[[np.ndarray, "BedCamera"], None]


class BedCamera(SimCamera):
    """A ``SimCamera`` whose slide lies ``exchange`` off its imaged pose, plus overlays."""

    def __init__(self, slide: Slide, config: CameraConfig | None = None,
                 look: Look | None = None, seed: int | None = None,
                 exchange: Exchange | None = None) -> None:
        super().__init__(slide, config, look, seed)
        self.exchange = exchange or Exchange()
        self.overlays: list[Overlay] = []

    def put(self, slide: Slide, exchange: Exchange, look: Look | None = None) -> None:
        """A new slide on the bed (the mount, and so the camera model, stay)."""
        self.slide, self.exchange = slide, exchange
        self.look = look or self.look
        self._xy = None
        self._appearance = {}

    def bed_to_slide(self, xy: np.ndarray) -> np.ndarray:
        """Bed points (..., 2) -> the same points on the slide as it was imaged."""
        return self.exchange.to_slide_xy(xy)

    def _bed_z(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        s = self.bed_to_slide(np.stack([x, y], axis=-1))
        return self.slide.surface.z(s[..., 0], s[..., 1])

    def surface_map(self) -> np.ndarray:
        """(H, W, 2) bed XY seen at each pixel centre, on the slide's true surface."""
        if self._xy is None:
            self._xy = self.model.pixel_plane_map(self._bed_z)
        return self._xy

    def robot_to_pixel(self, xy: np.ndarray) -> np.ndarray:
        """Exact projection of bed XY (..., 2) on the slide's surface to distorted pixels."""
        xy = np.asarray(xy, float)
        return self.model.robot_to_pixel(xy, self._bed_z(xy[..., 0], xy[..., 1]))

    def _sample_points(self) -> np.ndarray:
        return self.bed_to_slide(self.surface_map())

    def scene(self, look: Look | None = None) -> np.ndarray:
        scene = super().scene(look)
        for overlay in self.overlays:
            overlay(scene, self)
        return scene
