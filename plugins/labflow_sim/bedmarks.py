"""What the bed camera sees besides the slide: the probe's tips and a fixed fiducial plate.

* **The tips.** Each tip's end carries a small blue marker that the bed camera sees as a
  sharp spot while the tips are low (within ``FOCUS_MM`` of the surface under them, as at the
  travel height over the glass or the bed) and inside the field. The spots are where the tips
  truly are, on the bed (``Mechanics.contact``, not the slide frame of ``Gantry.true_pose``),
  at their height, each displaced by the bench's image-side noise (``mark_noise_px`` RMS per
  axis), drawn afresh and deterministically for every frame.
* **The fiducial plate.** A length standard from outside the gantry: a 1 mm thick frame plate
  fixed on the bed around the slide, its top flush with the glass top, with black dots
  printed on a ``PLATE_PITCH_MM`` grid in two strips left and right of the glass (columns
  ``PLATE_COLUMNS_MM``, rows ``PLATE_ROWS_MM``, in the plate's own frame). The plate lies on
  the bed a little off its nominal place (a shift and rotation drawn per lab seed); its
  printed pitch is exact. Each dot's centre is displaced by the same image-side noise.

Both paint on the noiseless scene (``BedCamera.overlays``); the frame's light, dust, blur and
sensor noise come after, as for the slide.
"""

from __future__ import annotations

import math

import numpy as np

from labflow_sim.bedcamera import BedCamera

FOCUS_MM = 3.5  # tips higher above the surface than this are out of focus: not seen
TIP_SIGMA_PX = 1.6  # the tip marker's spot, Gaussian sigma
TIP_RGB = (40.0, 90.0, 255.0)  # blue: no film, glass or bed colour is near it
PLATE_PITCH_MM = 3.0
PLATE_COLUMNS_MM = (12.0, 15.0, 18.0, 102.0, 105.0, 108.0)
PLATE_ROWS_MM = tuple(18.0 + PLATE_PITCH_MM * k for k in range(19))  # 18 .. 72
PLATE_Z_MM = 1.0  # the plate's top: flush with the glass top
PLATE_STRIPS_MM = ((10.5, 16.5, 19.5, 73.5), (100.5, 16.5, 109.5, 73.5))  # white print areas
DOT_RADIUS_MM = 0.4
_PAPER, _INK = 236.0, 24.0


def plate_points() -> np.ndarray:
    """(n, 2) the plate's dot centres in the plate's frame, column by column."""
    return np.array([(x, y) for x in PLATE_COLUMNS_MM for y in PLATE_ROWS_MM])


def _spot(scene: np.ndarray, centre: np.ndarray, sigma: float, rgb: np.ndarray,
          strength: float = 0.95) -> None:
    """Blend a Gaussian spot of colour ``rgb`` onto the scene at sub-pixel ``centre``."""
    h, w = scene.shape[:2]
    r = int(math.ceil(4 * sigma))
    x0, x1 = max(int(centre[0]) - r, 0), min(int(centre[0]) + r + 2, w)
    y0, y1 = max(int(centre[1]) - r, 0), min(int(centre[1]) + r + 2, h)
    if x0 >= x1 or y0 >= y1:
        return
    yy, xx = np.mgrid[y0:y1, x0:x1]
    a = strength * np.exp(-((xx - centre[0]) ** 2 + (yy - centre[1]) ** 2) / (2 * sigma**2))
    patch = scene[y0:y1, x0:x1]
    patch += (rgb - patch) * a[..., None].astype(np.float32)


def _disc(scene: np.ndarray, centre: np.ndarray, radius: float, level: float) -> None:
    """An anti-aliased disc of grey ``level`` (its edge one pixel soft)."""
    h, w = scene.shape[:2]
    r = int(math.ceil(radius + 2))
    x0, x1 = max(int(centre[0]) - r, 0), min(int(centre[0]) + r + 2, w)
    y0, y1 = max(int(centre[1]) - r, 0), min(int(centre[1]) + r + 2, h)
    if x0 >= x1 or y0 >= y1:
        return
    yy, xx = np.mgrid[y0:y1, x0:x1]
    d = np.hypot(xx - centre[0], yy - centre[1])
    a = np.clip(radius + 0.5 - d, 0.0, 1.0).astype(np.float32)
    patch = scene[y0:y1, x0:x1]
    patch += (np.float32(level) - patch) * a[..., None]


class BedMarks:
    """The overlay that paints the plate and the tips (see the module)."""

    def __init__(self, gantry: object, noise_px: float, seed: int) -> None:
        self.gantry = gantry
        self.noise_px = noise_px
        self.seed = seed
        rng = np.random.default_rng([seed, 0xF1D])
        self.plate_shift = rng.uniform(-0.3, 0.3, 2)  # where the plate lies off nominal
        self.plate_rotation_deg = float(rng.uniform(-0.2, 0.2))
        self._frames = 0

    def plate_on_bed(self, pts: np.ndarray) -> np.ndarray:
        """Plate-frame points (n, 2) -> where they lie on the bed."""
        t = math.radians(self.plate_rotation_deg)
        rot = np.array([[math.cos(t), -math.sin(t)], [math.sin(t), math.cos(t)]])
        return np.asarray(pts, float) @ rot.T + self.plate_shift

    def tips_on_bed(self) -> tuple[np.ndarray, float] | None:
        """(tips, 2) true tip positions on the bed and their height, or None while moving."""
        g = self.gantry
        if g.block is not None:  # type: ignore[attr-defined]
            return None  # a moving head is a blur, not a spot
        p = g.pos  # type: ignore[attr-defined]
        pose = g.mechanics.contact(p[0], p[1], p[3])  # type: ignore[attr-defined]
        return g.head.tips_for(pose), float(p[2])  # type: ignore[attr-defined]

    def __call__(self, scene: np.ndarray, camera: BedCamera) -> None:
        self._frames += 1
        rng = np.random.default_rng([self.seed, 0x7195, self._frames])
        model = camera.model
        scale = _mm_per_px(camera)
        for x0, y0, x1, y1 in PLATE_STRIPS_MM:
            corners = self.plate_on_bed(np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1]]))
            _fill(scene, model.robot_to_pixel(corners, PLATE_Z_MM), _PAPER)
        dots = model.robot_to_pixel(self.plate_on_bed(plate_points()), PLATE_Z_MM)
        dots = dots + rng.normal(0.0, self.noise_px, dots.shape)
        for c in dots:
            _disc(scene, c, DOT_RADIUS_MM / scale, _INK)
        tips = self.tips_on_bed()
        if tips is None:
            return
        xy, z = tips
        surface = self.gantry.surface_at(camera.bed_to_slide(xy))  # type: ignore[attr-defined]
        if np.any(z - surface > FOCUS_MM):
            return
        px = model.robot_to_pixel(xy, z) + rng.normal(0.0, self.noise_px, xy.shape)
        h, w = scene.shape[:2]
        rgb = np.asarray(TIP_RGB, np.float32)
        for c in px:
            if 0 <= c[0] < w and 0 <= c[1] < h:
                _spot(scene, c, TIP_SIGMA_PX, rgb)


def _mm_per_px(camera: BedCamera) -> float:
    c = np.array(camera.model.K[:2, 2])
    mm = camera.model.pixel_to_robot(np.array([c, c + [10.0, 0.0]]))
    return float(np.linalg.norm(mm[1] - mm[0]) / 10.0)


def _fill(scene: np.ndarray, quad_px: np.ndarray, level: float) -> None:
    import cv2

    mask = np.zeros(scene.shape[:2], np.uint8)
    cv2.fillConvexPoly(mask, np.rint(quad_px).astype(np.int32), 1)
    scene[mask > 0] = level


def install(lab: object) -> BedMarks:
    """Put the plate and tip overlay on an open lab's bed camera."""
    marks = BedMarks(lab.gantry, lab.bench.mark_noise_px, lab.bench.seed)  # type: ignore[attr-defined]
    lab.bed_camera.overlays.append(marks)  # type: ignore[attr-defined]
    return marks
