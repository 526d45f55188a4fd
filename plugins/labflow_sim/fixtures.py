"""The calibration fixtures a user would record, made through the simulated camera.

* Checkerboard photos at several board poses, for the intrinsics (``cv2.calibrateCamera``).
  They are rendered with the same lens, lighting, dust, blur and sensor noise as the slide.
* About 15 image/robot point pairs around the field: marks on the slide plane that the user
  jogs the probe onto; the robot side carries the jogging error (sigma 0.05 mm by default),
  the image side is the raw (distorted) pixel position at which each mark is detected: its
  exact projection, plus the detection noise of a real bench (``mark_noise_px`` RMS per
  axis; the realistic bench's is 0.3 px, ``realism``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from labflow_sim.camera import CameraModel
from labflow_sim.render import Look, finish

_PAPER, _INK = 236.0, 24.0  # display levels of the board's white and black


@dataclass(frozen=True)
class CheckerboardView:
    """One photo of the board; the pose maps board coordinates (mm) to camera coordinates."""

    image: np.ndarray  # BGR uint8
    R: np.ndarray  # board -> camera rotation
    origin: np.ndarray  # board origin (first inner corner) in camera coordinates, mm
    object_points: np.ndarray  # (n, 3) inner corners in board mm, row by row
    image_points: np.ndarray  # (n, 2) their exact distorted pixel positions


@dataclass(frozen=True)
class PointPairs:
    """Image/robot coordinate pairs on the plane at height ``z_mm``."""

    image_px: np.ndarray  # (n, 2) raw (distorted) pixels, as detected
    robot_mm: np.ndarray  # (n, 2) as the user recorded them (noisy)
    robot_true_mm: np.ndarray  # (n, 2) exact
    z_mm: float
    noise_mm: float

    def as_dict(self) -> dict:
        return {
            "image_px": self.image_px.tolist(),
            "robot_mm": self.robot_mm.tolist(),
            "robot_true_mm": self.robot_true_mm.tolist(),
            "z_mm": self.z_mm,
            "noise_mm": self.noise_mm,
        }


def board_object_points(pattern: tuple[int, int], square_mm: float) -> np.ndarray:
    """Inner corners (cols x rows pattern) in board mm, row by row, as OpenCV orders them."""
    cols, rows = pattern
    jj, ii = np.meshgrid(np.arange(rows), np.arange(cols), indexing="ij")
    return np.column_stack([ii.ravel() * square_mm, jj.ravel() * square_mm,
                            np.zeros(cols * rows)])


def _axis_angle(axis: np.ndarray, angle: float) -> np.ndarray:
    a = axis / np.linalg.norm(axis)
    k = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    return np.eye(3) + math.sin(angle) * k + (1 - math.cos(angle)) * (k @ k)


def _square_wave(q: np.ndarray, footprint: np.ndarray) -> np.ndarray:
    """+-1 alternating per unit cell of q, box-filtered over ``footprint`` cells (anti-aliased)."""
    a = np.floor(q)
    f = q - a
    d = np.minimum(f, 1.0 - f)
    sign = 1.0 - 2.0 * (np.mod(a, 2.0))
    return sign * np.clip(d / np.maximum(footprint, 1e-9), 0.0, 0.5) * 2.0


def _coverage(u: np.ndarray, lo: float, hi: float, footprint: np.ndarray) -> np.ndarray:
    """Share of a pixel (footprint wide) inside [lo, hi] along one board axis."""
    inside = np.minimum(u - lo, hi - u)
    return np.clip(inside / np.maximum(footprint, 1e-9) + 0.5, 0.0, 1.0)


def render_board(model: CameraModel, R: np.ndarray, origin: np.ndarray,
                 pattern: tuple[int, int], square_mm: float, background: float) -> np.ndarray:
    """The board's scene (H, W, 3 display RGB): squares, a one-square white margin, backdrop."""
    x, y = model.pixel_rays[..., 0], model.pixel_rays[..., 1]
    n = R[:, 2]
    s = float(n @ origin) / (n[0] * x + n[1] * y + n[2])  # ray (x, y, 1) meets the board
    # Board coordinates R^T (s (x, y, 1) - origin), in squares; float32 is ample here.
    rel = [s * x - origin[0], s * y - origin[1], s - origin[2]]
    u = ((R[0, 0] * rel[0] + R[1, 0] * rel[1] + R[2, 0] * rel[2]) / square_mm).astype(np.float32)
    v = ((R[0, 1] * rel[0] + R[1, 1] * rel[1] + R[2, 1] * rel[2]) / square_mm).astype(np.float32)
    # Pixel footprint in board squares along each board axis, from the local Jacobian.
    fu = np.hypot(*np.gradient(u))
    fv = np.hypot(*np.gradient(v))
    cols, rows = pattern
    # Ink = squares where the two square waves differ in sign. Each axis is box-filtered on its
    # own (the waves ignore the outer border, the coverages handle it), so edges and the
    # border with the white margin are anti-aliased alike.
    cu, cv = _coverage(u, -1, cols, fu), _coverage(v, -1, rows, fv)
    wu = _square_wave(np.clip(u, -0.5, cols - 0.5), fu) * cu
    wv = _square_wave(np.clip(v, -0.5, rows - 0.5), fv) * cv
    ink = 0.5 * (cu * cv - wu * wv)
    paper = _coverage(u, -2, cols + 1, fu) * _coverage(v, -2, rows + 1, fv)
    level = _PAPER + (_INK - _PAPER) * ink
    scene = background + (level - background) * paper
    scene[s <= 0] = background
    return np.repeat(scene.astype(np.float32)[..., None], 3, axis=-1)


def checkerboard_views(
    model: CameraModel,
    n_views: int = 12,
    pattern: tuple[int, int] = (9, 6),
    square_mm: float = 5.0,
    seed: int = 0,
    look: Look | None = None,
    tilt_deg: tuple[float, float] = (15.0, 40.0),
) -> list[CheckerboardView]:
    """Photos of a printed checkerboard held at ``n_views`` poses that fit in the frame."""
    if n_views < 1:
        raise ValueError("need at least one checkerboard view")
    look = look or Look()
    rng = np.random.default_rng(seed)
    w, h = model.size
    cols, rows = pattern
    obj = board_object_points(pattern, square_mm)
    paper = square_mm * np.array([[-2, -2, 0], [cols + 1, -2, 0], [cols + 1, rows + 1, 0],
                                  [-2, rows + 1, 0]], float)
    mid = square_mm * np.array([(cols - 1) / 2, (rows - 1) / 2, 0.0])
    views = []
    for _ in range(n_views):
        for _attempt in range(500):
            axis_angle = rng.uniform(0, 2 * math.pi)
            tilt = math.radians(rng.uniform(*tilt_deg))
            R = _axis_angle(np.array([math.cos(axis_angle), math.sin(axis_angle), 0.0]), tilt)
            R = R @ _axis_angle(np.array([0.0, 0.0, 1.0]), math.radians(rng.uniform(-25, 25)))
            target = model.normalised(np.array([rng.uniform(0.2, 0.8) * w,
                                                rng.uniform(0.2, 0.8) * h]))
            depth = model.config.height_mm * rng.uniform(0.85, 1.1)
            origin = np.append(target, 1.0) * depth - R @ mid
            corners = model.project_camera(paper @ R.T + origin)
            if (corners.min(0) > 8).all() and (corners < np.array([w, h]) - 8).all():
                break
        else:
            raise ValueError("no board pose fits in the frame: the board is too large")
        scene = render_board(model, R, origin, pattern, square_mm,
                             background=float(np.mean(look.background_rgb)) * 0.6)
        image = finish(scene, look, model.config, rng)
        views.append(CheckerboardView(image, R, origin, obj,
                                      model.project_camera(obj @ R.T + origin)))
    return views


def point_pairs(model: CameraModel, n: int = 15, noise_mm: float = 0.05, seed: int = 0,
                margin: float = 0.06, mark_noise_px: float = 0.0) -> PointPairs:
    """``n`` marks spread over the field (a jittered grid), as image/robot pairs; each mark
    is detected ``mark_noise_px`` (RMS per axis) off its exact projection."""
    if n < 4:
        raise ValueError("a homography needs at least 4 point pairs")
    rng = np.random.default_rng(seed)
    w, h = model.size
    cols = math.ceil(math.sqrt(n * w / h))
    grid_rows = math.ceil(n / cols)
    uu = np.linspace(margin * w, (1 - margin) * w, cols)
    vv = np.linspace(margin * h, (1 - margin) * h, grid_rows)
    cells = np.array([(u, v) for v in vv for u in uu])[:n]
    jitter = rng.uniform(-0.3, 0.3, cells.shape) * np.array([uu[1] - uu[0] if cols > 1 else 0,
                                                              vv[1] - vv[0] if grid_rows > 1
                                                              else 0]) * 0.5
    px_guess = np.clip(cells + jitter, [4, 4], [w - 5, h - 5])
    robot_true = model.pixel_to_robot(px_guess)
    image_px = model.robot_to_pixel(robot_true)
    robot = robot_true + rng.normal(0.0, noise_mm, robot_true.shape)
    if mark_noise_px:  # its own stream: the robot side stays as it was without it
        marks = np.random.default_rng([seed, 0x3A2C])
        image_px = image_px + marks.normal(0.0, mark_noise_px, image_px.shape)
    return PointPairs(image_px, robot, robot_true, model.plane_z, noise_mm)
