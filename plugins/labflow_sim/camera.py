"""The simulated camera's geometry: OpenCV's pinhole model with lens distortion and a tilt.

World coordinates for the camera are the robot frame with depth pointing down:
``(X, Y, -Z)``, a right-handed frame in which a camera looking straight down sees robot X
along image x and robot Y along image y (DESIGN.md section 5). A small tilt and roll of the
camera make the view slightly perspective; distortion is OpenCV's five-coefficient model
(k1, k2, p1, p2, k3), so ``cv2.calibrateCamera`` estimates exactly these parameters.
"""

from __future__ import annotations

import math

import numpy as np
from pydantic import BaseModel, ConfigDict, Field


class CameraConfig(BaseModel):
    """The camera and its placement over the slide. Defaults see the default slide whole."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    width: int = Field(1400, ge=64, le=8192)
    height: int = Field(900, ge=64, le=8192)
    focal_px: float = Field(3500.0, gt=0, description="fx; fy = fx * aspect")
    aspect: float = Field(1.002, gt=0.5, lt=2.0)
    principal_offset_px: tuple[float, float] = Field((6.0, -4.0),
                                                     description="(cx, cy) minus image centre")
    distortion: tuple[float, float, float, float, float] = Field(
        (-0.18, 0.25, 8e-4, -5e-4, 0.0), description="k1, k2, p1, p2, k3 (OpenCV order)")
    height_mm: float = Field(250.0, gt=10, description="lens to glass top, along the axis")
    look_at_mm: tuple[float, float] | None = Field(
        None, description="robot XY under the camera (default: the slide's centre)")
    tilt_deg: tuple[float, float] = Field((1.2, -0.8), description="about image x and y")
    roll_deg: float = Field(0.4, description="about the optical axis")
    noise_sigma: float = Field(2.0, ge=0, description="read noise, DN (8-bit)")
    shot_noise: float = Field(0.4, ge=0, description="shot-noise variance per DN of signal")
    blur_px: float = Field(0.7, ge=0, description="lens blur, Gaussian sigma in pixels")


def _rotation(ax_deg: float, ay_deg: float, az_deg: float) -> np.ndarray:
    ax, ay, az = (math.radians(v) for v in (ax_deg, ay_deg, az_deg))
    rx = np.array([[1, 0, 0], [0, math.cos(ax), -math.sin(ax)], [0, math.sin(ax), math.cos(ax)]])
    ry = np.array([[math.cos(ay), 0, math.sin(ay)], [0, 1, 0], [-math.sin(ay), 0, math.cos(ay)]])
    rz = np.array([[math.cos(az), -math.sin(az), 0], [math.sin(az), math.cos(az), 0], [0, 0, 1]])
    return rz @ ry @ rx


def distort(x: np.ndarray, y: np.ndarray, d: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """OpenCV's distortion of normalised coordinates."""
    k1, k2, p1, p2, k3 = d
    r2 = x * x + y * y
    radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
    xd = x * radial + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x)
    yd = y * radial + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y
    return xd, yd


def undistort(xd: np.ndarray, yd: np.ndarray, d: np.ndarray, iterations: int = 8
              ) -> tuple[np.ndarray, np.ndarray]:
    """Inverse of :func:`distort` by fixed-point iteration (converges for mild lenses)."""
    x, y = np.array(xd, float), np.array(yd, float)
    for _ in range(iterations):
        ex, ey = distort(x, y, d)
        x -= ex - xd
        y -= ey - yd
    return x, y


def _linear_weights(n: int, step: int, n_coarse: int) -> np.ndarray:
    """(n, n_coarse) weights that linearly interpolate samples taken every ``step`` points."""
    p = np.arange(n) / step
    j = np.minimum(p.astype(int), n_coarse - 2)
    f = p - j
    out = np.zeros((n, n_coarse))
    out[np.arange(n), j] = 1.0 - f
    out[np.arange(n), j + 1] = f
    return out


_SHARED_RAYS: dict[tuple, np.ndarray] = {}  # intrinsics -> pixel rays


class CameraModel:
    """A placed camera: intrinsics ``K``, ``dist``, and the pose ``R``, ``t`` (world -> camera)."""

    def __init__(self, config: CameraConfig | None = None,
                 look_at: tuple[float, float] = (60.0, 45.0), plane_z: float = 1.0) -> None:
        self.config = cfg = config or CameraConfig()
        self.plane_z = plane_z
        self.size = (cfg.width, cfg.height)
        cx = 0.5 * (cfg.width - 1) + cfg.principal_offset_px[0]
        cy = 0.5 * (cfg.height - 1) + cfg.principal_offset_px[1]
        self.K = np.array([[cfg.focal_px, 0.0, cx], [0.0, cfg.focal_px * cfg.aspect, cy],
                           [0.0, 0.0, 1.0]])
        self.dist = np.array(cfg.distortion, float)
        self.R = _rotation(cfg.tilt_deg[0], cfg.tilt_deg[1], cfg.roll_deg)
        target = cfg.look_at_mm or look_at
        # The optical axis passes through the target, ``height_mm`` from it along the axis.
        axis = self.R[2]  # the camera's +z (viewing direction) in world coordinates
        self.center = np.array([target[0], target[1], -plane_z]) - cfg.height_mm * axis
        self.t = -self.R @ self.center

    @property
    def rvec(self) -> np.ndarray:
        """The rotation as a Rodrigues vector, as ``cv2.solvePnP`` would report it."""
        import cv2

        return cv2.Rodrigues(self.R)[0].ravel()

    # --- robot <-> pixel ------------------------------------------------------------------

    def project(self, xyz: np.ndarray) -> np.ndarray:
        """Robot points (..., 3) = X, Y, Z (mm, Z up) -> distorted pixel coordinates (..., 2)."""
        p = np.asarray(xyz, float)
        world = np.stack([p[..., 0], p[..., 1], -p[..., 2]], axis=-1)
        return self.project_camera(world @ self.R.T + self.t)

    def project_camera(self, cam: np.ndarray) -> np.ndarray:
        """Camera-frame points (..., 3) -> distorted pixel coordinates (..., 2)."""
        xd, yd = distort(cam[..., 0] / cam[..., 2], cam[..., 1] / cam[..., 2], self.dist)
        return np.stack([self.K[0, 0] * xd + self.K[0, 2], self.K[1, 1] * yd + self.K[1, 2]],
                        axis=-1)

    def robot_to_pixel(self, xy: np.ndarray, z: np.ndarray | float | None = None) -> np.ndarray:
        """Robot XY (..., 2) at height ``z`` (default: the nominal plane) -> pixels (..., 2)."""
        xy = np.asarray(xy, float)
        zz = np.broadcast_to(self.plane_z if z is None else z, xy.shape[:-1])
        return self.project(np.concatenate([xy, zz[..., None]], axis=-1))

    def normalised(self, uv: np.ndarray) -> np.ndarray:
        """Distorted pixels (..., 2) -> undistorted normalised image coordinates (..., 2)."""
        uv = np.asarray(uv, float)
        xd = (uv[..., 0] - self.K[0, 2]) / self.K[0, 0]
        yd = (uv[..., 1] - self.K[1, 2]) / self.K[1, 1]
        return np.stack(undistort(xd, yd, self.dist), axis=-1)

    def rays_to_plane(self, xn: np.ndarray, z: np.ndarray | float) -> np.ndarray:
        """Where the rays through normalised points (..., 2) meet the plane at height z."""
        r, x, y = self.R, xn[..., 0], xn[..., 1]
        dx, dy, dz = (r[0, k] * x + r[1, k] * y + r[2, k] for k in range(3))  # R^T (x, y, 1)
        s = (-np.asarray(z, float) - self.center[2]) / dz
        return np.stack([self.center[0] + s * dx, self.center[1] + s * dy], axis=-1)

    def pixel_to_robot(self, uv: np.ndarray, z: np.ndarray | float | None = None) -> np.ndarray:
        """Distorted pixels (..., 2) -> robot XY on the plane at height z (default nominal)."""
        return self.rays_to_plane(self.normalised(uv), self.plane_z if z is None else z)

    def homography(self, z: float | None = None) -> np.ndarray:
        """3x3 H mapping robot (X, Y, 1) on the plane at z to *undistorted* pixels."""
        z = self.plane_z if z is None else z
        r = self.R
        # World point (X, Y, -z): camera = X r1 + Y r2 + (t - z r3).
        m = np.column_stack([r[:, 0], r[:, 1], self.t - z * r[:, 2]])
        h = self.K @ m
        return h / h[2, 2]

    # --- per-pixel rays (cached) ----------------------------------------------------------

    @property
    def pixel_rays(self) -> np.ndarray:
        """(H, W, 2) undistorted normalised coordinates of every pixel centre (read-only).

        They depend on the intrinsics only, so cameras that share them (a campaign's camera,
        slide after slide) share one array, built once (20 MB at the default 1400 x 900).
        """
        key = (self.size, self.K.tobytes(), self.dist.tobytes())
        rays = _SHARED_RAYS.get(key)
        if rays is None:
            rays = self._solve_pixel_rays()
            rays.setflags(write=False)
            _SHARED_RAYS.clear()  # one camera at a time in practice: keep the latest only
            _SHARED_RAYS[key] = rays
        return rays

    def _solve_pixel_rays(self) -> np.ndarray:
        """Solved exactly on a grid every 8 pixels and bilinearly interpolated: the map is
        smooth enough that the error stays far below 1e-3 px."""
        w, h = self.size
        step = 8
        gu = np.arange(0, w + step, step, dtype=float)
        gv = np.arange(0, h + step, step, dtype=float)
        coarse = self.normalised(np.stack(np.meshgrid(gu, gv), axis=-1))
        # Bilinear = linear along v, then along u: two small dense matrix products.
        av, au = _linear_weights(h, step, len(gv)), _linear_weights(w, step, len(gu))
        return np.stack([av @ coarse[..., k] @ au.T for k in range(2)], axis=-1)

    def pixel_plane_map(self, surface_z=None) -> np.ndarray:
        """(H, W, 2) robot XY seen at every pixel on a surface ``surface_z(x, y)`` (or the plane).

        The rays meet a curved surface after two refinements: heights vary by tenths of a mm
        250 mm below the lens, so the first guess is already within microns.
        """
        rays = self.pixel_rays
        xy = self.rays_to_plane(rays, self.plane_z)
        if surface_z is not None:
            for _ in range(2):
                xy = self.rays_to_plane(rays, surface_z(xy[..., 0], xy[..., 1]))
        return xy

    def truth(self) -> dict:
        """The exact camera, as JSON: intrinsics, distortion, pose, plane homography."""
        return {
            "size": list(self.size),
            "K": self.K.tolist(),
            "dist": self.dist.tolist(),
            "R": self.R.tolist(),
            "t_mm": self.t.tolist(),
            "rvec": self.rvec.tolist(),
            "plane_z_mm": self.plane_z,
            "homography_robot_to_undistorted_px": self.homography().tolist(),
            "frame": "world = (X, Y, -Z) of the robot frame; camera = R world + t",
        }
