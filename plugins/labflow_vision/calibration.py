"""Camera calibration: intrinsics and distortion, the plane homography, the residual mesh.

The chain from a raw camera pixel to the robot frame (mm) is

    raw px --undistort (K, dist)--> undistorted px --H--> plane mm --+ mesh--> robot mm

* ``K`` and ``dist`` (the paper's K_cam->img) come from checkerboard photos
  (``cv2.findChessboardCornersSB``, ``cv2.calibrateCamera``). Without boards the chain starts
  at the homography, and the mesh has to carry the lens distortion too (badly: prefer boards).
* ``H`` (K_img->robot) is fitted to taught image/robot point pairs on the slide plane. With a
  calibrated lens it is first fitted as the plane's pose seen through ``K`` (6 parameters: a
  rigid, metric robot frame) and as a free homography (8: also absorbs axis scale and skew of
  a gantry); leave-one-out error picks, preferring the pose, whose fewer parameters carry
  less of the pairs' jogging noise into the map.
* The mesh (:mod:`labflow_vision.mesh`) corrects the smooth residual that ``H`` leaves.

A :class:`Calibration` is a pixel map: ``to_mm(px)`` and ``to_px(mm)`` on (..., 2) arrays.
It is saved as a small JSON (or YAML) file that recipes reference; it keeps the pairs, so the
mesh is rebuilt exactly on load.
"""

from __future__ import annotations

import json
import math
import time
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from labflow.errors import UsageError
from labflow_vision import mesh as meshes

FORMAT = "labflow-calibration/1"
MIN_PAIRS = 6  # four fix a homography; two more give a leave-one-out check any meaning


# --- intrinsics -----------------------------------------------------------------------------


@dataclass
class Intrinsics:
    """Camera matrix and OpenCV distortion (k1, k2, p1, p2, k3) for one image size."""

    K: np.ndarray
    dist: np.ndarray
    size: tuple[int, int]  # width, height
    rms_px: float = 0.0
    views: int = 0
    radial_sd: tuple[float, float] | None = None  # standard errors of k1, k2 from the boards

    def undistort(self, px: np.ndarray, iterations: int = 30) -> np.ndarray:
        """Raw pixels (..., 2) -> undistorted pixels, by fixed-point iteration."""
        px = np.asarray(px, float)
        fx, fy, cx, cy = self.K[0, 0], self.K[1, 1], self.K[0, 2], self.K[1, 2]
        xd, yd = (px[..., 0] - cx) / fx, (px[..., 1] - cy) / fy
        x, y = xd.copy(), yd.copy()
        for _ in range(iterations):
            ex, ey = _distort(x, y, self.dist)
            dx, dy = ex - xd, ey - yd
            x, y = x - dx, y - dy
            if max(float(np.max(np.abs(dx), initial=0)), float(np.max(np.abs(dy), initial=0))
                   ) < 1e-12:
                break
        return np.stack([x * fx + cx, y * fy + cy], axis=-1)

    def distort(self, px: np.ndarray) -> np.ndarray:
        """Undistorted pixels (..., 2) -> raw pixels."""
        px = np.asarray(px, float)
        fx, fy, cx, cy = self.K[0, 0], self.K[1, 1], self.K[0, 2], self.K[1, 2]
        xd, yd = _distort((px[..., 0] - cx) / fx, (px[..., 1] - cy) / fy, self.dist)
        return np.stack([xd * fx + cx, yd * fy + cy], axis=-1)

    def with_radial(self, k1: float, k2: float) -> Intrinsics:
        dist = self.dist.copy()
        dist[:2] = (k1, k2)
        return replace(self, dist=dist)

    def as_dict(self) -> dict:
        return {"camera_matrix": self.K.tolist(), "distortion": self.dist.tolist(),
                "size": list(self.size), "rms_px": self.rms_px, "views": self.views,
                "radial_sd": list(self.radial_sd) if self.radial_sd else None}

    @classmethod
    def from_dict(cls, doc: dict) -> Intrinsics:
        sd = doc.get("radial_sd")
        return cls(np.array(doc["camera_matrix"], float), np.array(doc["distortion"], float),
                   tuple(doc["size"]), float(doc.get("rms_px", 0.0)), int(doc.get("views", 0)),
                   (float(sd[0]), float(sd[1])) if sd else None)


def _distort(x: np.ndarray, y: np.ndarray, d: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """OpenCV's five-coefficient distortion of normalised coordinates."""
    k1, k2, p1, p2, k3 = (list(d) + [0.0] * 5)[:5]
    r2 = x * x + y * y
    radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
    return (x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x),
            y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y)


def find_board(image: np.ndarray, pattern: tuple[int, int]) -> np.ndarray | None:
    """Inner-corner pixels (n, 2) of a checkerboard with ``pattern`` = (cols, rows), or None.

    OpenCV's sector-based detector: sub-pixel accurate without a separate refinement, and
    it gives up quickly on photos without the board.
    """
    import cv2

    grey = cv2.cvtColor(image, cv2.COLOR_BGR2GRAY) if image.ndim == 3 else image
    ok, corners = cv2.findChessboardCornersSB(grey, pattern, flags=cv2.CALIB_CB_NORMALIZE_IMAGE)
    return corners.reshape(-1, 2).astype(float) if ok else None


def board_points(pattern: tuple[int, int], square_mm: float) -> np.ndarray:
    """The board's inner corners in board mm, row by row as OpenCV returns them."""
    cols, rows = pattern
    jj, ii = np.mgrid[0:rows, 0:cols]
    return np.column_stack([ii.ravel(), jj.ravel(), np.zeros(cols * rows)]) * square_mm


def calibrate_intrinsics(images: list[tuple[str, np.ndarray]], pattern: tuple[int, int],
                         square_mm: float, warnings: list[str] | None = None) -> Intrinsics:
    """Intrinsics from named checkerboard photos; a photo without the board is an error.

    With fewer than three views the principal point is held at the centre and tangential
    distortion and k3 at zero: one or two views cannot separate them.
    """
    import cv2

    if not images:
        raise UsageError("no checkerboard images given")
    sizes = {img.shape[1::-1] for _, img in images}
    if len(sizes) > 1:
        raise UsageError(f"checkerboard images differ in size: {sorted(sizes)}")
    size = sizes.pop()
    obj, found = [], []
    for name, img in images:
        corners = find_board(img, pattern)
        if corners is None:
            raise UsageError(f"{name}: no {pattern[0]}x{pattern[1]} checkerboard found "
                             "(--pattern counts inner corners, columns x rows)")
        obj.append(board_points(pattern, square_mm).astype(np.float32))
        found.append(corners.astype(np.float32))
    flags = cv2.CALIB_FIX_K3
    if len(found) < 3:
        flags |= (cv2.CALIB_FIX_PRINCIPAL_POINT | cv2.CALIB_ZERO_TANGENT_DIST
                  | cv2.CALIB_FIX_ASPECT_RATIO)
        if warnings is not None:
            warnings.append(f"{len(found)} checkerboard view(s): principal point held at the "
                            "centre and tangential distortion at zero (use 8 or more views)")
    w, h = size
    k0 = np.array([[max(w, h), 0, (w - 1) / 2], [0, max(w, h), (h - 1) / 2], [0, 0, 1]], float)
    if len(found) < 3:
        flags |= cv2.CALIB_USE_INTRINSIC_GUESS
    rms, K, dist, _, _, sd, _, _ = cv2.calibrateCameraExtended(obj, found, size, k0, None,
                                                                flags=flags)
    if not math.isfinite(rms) or K[0, 0] <= 0 or K[1, 1] <= 0:
        raise UsageError("camera calibration did not converge: use more, and more tilted, "
                         "board views")
    sd = sd.ravel()  # fx, fy, cx, cy, k1, k2, p1, p2, k3, ...
    radial_sd = (float(sd[4]), float(sd[5])) if np.isfinite(sd[4:6]).all() else None
    return Intrinsics(K, dist.ravel()[:5].astype(float), (int(w), int(h)), float(rms),
                      len(found), radial_sd)


def refine_radial(intrinsics: Intrinsics, image_px: np.ndarray, robot_mm: np.ndarray
                  ) -> Intrinsics:
    """k1, k2 re-estimated from the boards *and* the taught pairs (a MAP estimate).

    Boards held near the centre leave the radial terms loose at the corners, where the pairs
    reach; their standard errors weigh the board values as a prior against the pairs'
    residuals after the homography (noise estimated from those residuals).
    """
    from scipy.optimize import least_squares

    if intrinsics.radial_sd is None or min(intrinsics.radial_sd) <= 0:
        return intrinsics
    k0 = intrinsics.dist[:2].copy()
    prior = np.asarray(intrinsics.radial_sd, float)
    n = len(image_px)

    def residuals(k: np.ndarray) -> np.ndarray:
        und = intrinsics.with_radial(*k).undistort(image_px, iterations=12)
        H = dlt_homography(und, robot_mm)  # smooth in k, unlike an iterative fit
        return (apply_homography(H, und) - robot_mm).ravel()

    r0 = residuals(k0)
    sigma = max(float(np.sqrt(np.sum(r0 * r0) / max(2 * n - 8, 1))), 0.005)

    def cost(k: np.ndarray) -> np.ndarray:
        return np.r_[residuals(k) / sigma, (k - k0) / prior]

    sol = least_squares(cost, k0, x_scale=prior, diff_step=1e-4, max_nfev=100)
    better = sol.cost < 0.5 * float(np.sum(cost(k0) ** 2))
    return intrinsics.with_radial(*sol.x) if better else intrinsics


# --- point pairs and the plane mapping ------------------------------------------------------


def apply_homography(H: np.ndarray, pts: np.ndarray) -> np.ndarray:
    pts = np.asarray(pts, float)
    x, y = pts[..., 0], pts[..., 1]
    w = H[2, 0] * x + H[2, 1] * y + H[2, 2]
    return np.stack([(H[0, 0] * x + H[0, 1] * y + H[0, 2]) / w,
                     (H[1, 0] * x + H[1, 1] * y + H[1, 2]) / w], axis=-1)


def dlt_homography(src: np.ndarray, dst: np.ndarray) -> np.ndarray:
    """The normalised direct linear transform: a homography in closed form."""

    def normaliser(p: np.ndarray) -> np.ndarray:
        c = p.mean(0)
        s = math.sqrt(2) / max(float(np.mean(np.linalg.norm(p - c, axis=1))), 1e-12)
        return np.array([[s, 0, -s * c[0]], [0, s, -s * c[1]], [0, 0, 1]])

    ts, td = normaliser(src), normaliser(dst)
    a, b = apply_homography(ts, src), apply_homography(td, dst)
    one, zero = np.ones(len(a)), np.zeros((len(a), 3))
    pa = np.column_stack([a, one])
    rows = np.vstack([np.column_stack([pa, zero, -b[:, :1] * pa]),
                      np.column_stack([zero, pa, -b[:, 1:] * pa])])
    h = np.linalg.svd(rows)[2][-1].reshape(3, 3)
    H = np.linalg.inv(td) @ h @ ts
    return H / H[2, 2]


def fit_homography(src: np.ndarray, dst: np.ndarray) -> np.ndarray:
    """Least-squares homography src -> dst (normalised DLT refined by OpenCV)."""
    import cv2

    H, _ = cv2.findHomography(np.asarray(src, np.float64), np.asarray(dst, np.float64), 0)
    if H is None or not np.all(np.isfinite(H)):
        raise UsageError("no homography fits these point pairs (degenerate layout)")
    return H / H[2, 2]


def pose_homography(src: np.ndarray, dst: np.ndarray, K: np.ndarray) -> np.ndarray:
    """The homography undistorted px -> plane mm of a plane seen by a pinhole camera ``K``.

    Six parameters (the plane's rotation and offset) from ``cv2.solvePnP``, which minimises
    the image-side error; looking down at a slide the map is close to a uniform scale, so that
    is the robot-side error too, up to the scale.
    """
    import cv2

    obj = np.column_stack([dst, np.zeros(len(dst))]).astype(np.float64)
    ok, rvec, tvec = cv2.solvePnP(obj, np.asarray(src, np.float64), K, None,
                                  flags=cv2.SOLVEPNP_ITERATIVE)
    R, _ = cv2.Rodrigues(rvec)
    H = np.linalg.inv(K @ np.column_stack([R[:, 0], R[:, 1], tvec.ravel()]))
    if not ok or not np.all(np.isfinite(H)):
        raise UsageError("no camera pose fits these point pairs (degenerate layout)")
    return H / H[2, 2]


def plane_fit(src: np.ndarray, dst: np.ndarray, smoothing: float | None,
              K: np.ndarray | None = None):
    """A predictor undistorted px -> mm: the plane map (a pose through ``K`` if given, else a
    free homography), plus a mesh unless ``smoothing`` is None."""
    H = fit_homography(src, dst) if K is None else pose_homography(src, dst, K)
    pred = apply_homography(H, src)
    mesh = None if smoothing is None else meshes.ResidualMesh(pred, dst - pred, smoothing)

    def predict(q: np.ndarray) -> np.ndarray:
        p = apply_homography(H, q)
        return p + mesh(p) if mesh is not None else p

    predict.H, predict.mesh = H, mesh  # type: ignore[attr-defined]
    return predict


def check_pairs(image_px: np.ndarray, robot_mm: np.ndarray) -> None:
    """Refuse pairs that cannot give a trustworthy mapping, naming the problem."""
    if image_px.ndim != 2 or image_px.shape[1:] != (2,) or robot_mm.shape != image_px.shape:
        raise UsageError("point pairs need matching lists of [x, y] pixels and [x, y] mm")
    n = len(image_px)
    if n < MIN_PAIRS:
        raise UsageError(f"{n} point pairs are too few: a homography needs 4 and a held-out "
                         f"check needs more; teach at least {MIN_PAIRS} spread over the field")
    if not (np.isfinite(image_px).all() and np.isfinite(robot_mm).all()):
        raise UsageError("point pairs contain a value that is not a finite number")
    for pts, what, tol in ((image_px, "pixel", 1.0), (robot_mm, "robot", 0.01)):
        d = np.linalg.norm(pts[:, None] - pts[None], axis=-1) + np.eye(n) * 1e9
        i, j = np.unravel_index(np.argmin(d), d.shape)
        if d[i, j] < tol:
            raise UsageError(f"pairs {min(i, j) + 1} and {max(i, j) + 1} are the same "
                             f"{what} point: each pair must be a different mark")
        centred = pts - pts.mean(0)
        s = np.linalg.svd(centred, compute_uv=False)
        if s[1] < 0.05 * s[0]:
            raise UsageError(f"the {n} {what} points lie (nearly) on one line: spread the "
                             "marks over the whole field")


@dataclass
class Calibration:
    """Raw camera pixels <-> robot mm on the slide plane."""

    size: tuple[int, int]  # the image's width and height
    homography: np.ndarray  # undistorted px -> plane mm
    intrinsics: Intrinsics | None = None
    mesh: meshes.ResidualMesh | None = None
    image_px: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))
    robot_mm: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))
    report: dict[str, Any] = field(default_factory=dict)
    source: str = ""
    kinematics: dict[str, Any] | None = None  # the arm model of ``calibrate --auto``

    def __post_init__(self) -> None:
        self._inverse = np.linalg.inv(self.homography)

    def undistort(self, px: np.ndarray) -> np.ndarray:
        return self.intrinsics.undistort(px) if self.intrinsics else np.asarray(px, float)

    def to_mm(self, px: np.ndarray) -> np.ndarray:
        """Raw image pixels (..., 2) -> robot mm (..., 2)."""
        p = apply_homography(self.homography, self.undistort(px))
        return p + self.mesh(p) if self.mesh is not None else p

    def to_px(self, mm: np.ndarray) -> np.ndarray:
        """Robot mm (..., 2) -> raw image pixels (..., 2)."""
        mm = np.asarray(mm, float)
        plane = self.mesh.invert(mm) if self.mesh is not None else mm
        und = apply_homography(self._inverse, plane)
        return self.intrinsics.distort(und) if self.intrinsics else und

    def mm_per_px(self) -> float:
        """The mean scale at the image centre."""
        c = np.array([self.size[0] / 2, self.size[1] / 2])
        p = self.to_mm(np.array([c, c + [1.0, 0.0], c + [0.0, 1.0]]))
        return float(0.5 * (np.linalg.norm(p[1] - p[0]) + np.linalg.norm(p[2] - p[0])))

    def field_mm(self) -> tuple[float, float, float, float]:
        """(x0, y0, x1, y1): the robot-frame box the image's border encloses."""
        w, h = self.size
        t = np.linspace(0, 1, 33)
        border = np.concatenate([
            np.column_stack([t * (w - 1), np.zeros_like(t)]),
            np.column_stack([t * (w - 1), np.full_like(t, h - 1)]),
            np.column_stack([np.zeros_like(t), t * (h - 1)]),
            np.column_stack([np.full_like(t, w - 1), t * (h - 1)]),
        ])
        mm = self.to_mm(border)
        return (float(mm[:, 0].min()), float(mm[:, 1].min()), float(mm[:, 0].max()),
                float(mm[:, 1].max()))

    # --- files ----------------------------------------------------------------------------

    def as_dict(self) -> dict:
        return {
            "format": FORMAT,
            "created": time.strftime("%Y-%m-%dT%H:%M:%S"),
            "image_size": list(self.size),
            "intrinsics": self.intrinsics.as_dict() if self.intrinsics else None,
            "homography": self.homography.tolist(),
            "mesh": None if self.mesh is None else {"kind": "thin_plate_spline",
                                                    "smoothing": self.mesh.smoothing},
            "pairs": {"image_px": self.image_px.tolist(), "robot_mm": self.robot_mm.tolist()},
            "report": self.report,
            **({"kinematics": self.kinematics} if self.kinematics else {}),
        }

    def save(self, path: str | Path) -> Path:
        p = Path(path)
        doc = self.as_dict()
        if p.suffix.lower() in (".yaml", ".yml"):
            import yaml

            text = yaml.safe_dump(doc, sort_keys=False, default_flow_style=None)
        else:
            text = json.dumps(doc, indent=1)
        try:
            p.write_text(text)
        except OSError as exc:
            raise UsageError(f"cannot write calibration '{p}': {exc.strerror}") from None
        return p

    @classmethod
    def load(cls, path: str | Path) -> Calibration:
        """Read a calibration file; anything wrong with it is one UsageError line."""
        from labflow.userfiles import read_yaml

        p = Path(path)
        doc, _ = read_yaml(p, "calibration file")
        if not isinstance(doc, dict) or doc.get("format") != FORMAT:
            raise UsageError(f"{p}: not a labflow calibration (expected format '{FORMAT}')")
        try:
            return cls.from_dict(doc, str(p))
        except (KeyError, TypeError, ValueError, np.linalg.LinAlgError) as exc:
            raise UsageError(f"{p}: damaged calibration ({type(exc).__name__}: {exc})") from None

    @classmethod
    def from_dict(cls, doc: dict, source: str = "") -> Calibration:
        intr = Intrinsics.from_dict(doc["intrinsics"]) if doc.get("intrinsics") else None
        H = np.array(doc["homography"], float)
        if H.shape != (3, 3) or not np.isfinite(H).all():
            raise ValueError("homography must be 3x3 finite numbers")
        pairs = doc.get("pairs") or {}
        image_px = np.array(pairs.get("image_px", []), float).reshape(-1, 2)
        robot_mm = np.array(pairs.get("robot_mm", []), float).reshape(-1, 2)
        mesh = None
        if doc.get("mesh"):
            # Rebuilt from the pairs exactly as it was fitted.
            pred = apply_homography(H, intr.undistort(image_px) if intr else image_px)
            mesh = meshes.ResidualMesh(pred, robot_mm - pred, float(doc["mesh"]["smoothing"]))
        kinematics = doc.get("kinematics")
        if kinematics is not None:
            from labflow.kinematics import ArmModel

            ArmModel.from_dict(kinematics)  # a damaged section fails here, not at a move
        return cls(tuple(doc["image_size"]), H, intr, mesh, image_px, robot_mm,
                   dict(doc.get("report") or {}), source, kinematics)


def calibrate(image_px: np.ndarray, robot_mm: np.ndarray, size: tuple[int, int],
              intrinsics: Intrinsics | None = None, mesh: bool = True,
              refine: bool = True) -> Calibration:
    """Fit the mapping and report its error on held-out pairs.

    The whole procedure (radial refinement, mesh choice, homography) is repeated for every
    left-out pair, so the held-out figure is not flattered by choices made on that pair.
    """
    image_px, robot_mm = np.asarray(image_px, float), np.asarray(robot_mm, float)
    check_pairs(image_px, robot_mm)
    if intrinsics is not None and tuple(intrinsics.size) != tuple(size):
        raise UsageError(f"the intrinsics are for {intrinsics.size[0]}x{intrinsics.size[1]} "
                         f"images, the pairs for {size[0]}x{size[1]}")

    def fit_all(px: np.ndarray, mm: np.ndarray) -> tuple[Intrinsics | None, Any, float | None]:
        lens = intrinsics
        if lens is not None and refine:
            lens = refine_radial(lens, px, mm)
        und = lens.undistort(px) if lens else px
        fit = plane_fit
        if lens is not None:
            def pose_fit(s: np.ndarray, d: np.ndarray, smoothing: float | None) -> Any:
                return plane_fit(s, d, smoothing, lens.K)

            free = meshes.rms(meshes.loo_errors(und, mm, plane_fit, None))
            posed = meshes.rms(meshes.loo_errors(und, mm, pose_fit, None))
            fit = plane_fit if free < 0.95 * posed else pose_fit  # the pose unless clearly worse
        smoothing = meshes.choose_smoothing(und, mm, fit) if mesh else None
        predict = fit(und, mm, smoothing)
        predict.model = "homography" if fit is plane_fit else "pose"  # type: ignore[attr-defined]
        return lens, predict, smoothing

    n = len(image_px)
    held_out = np.empty((n, 2))
    for i in range(n):
        keep = np.arange(n) != i
        lens, predict, _ = fit_all(image_px[keep], robot_mm[keep])
        und = lens.undistort(image_px[i:i + 1]) if lens else image_px[i:i + 1]
        held_out[i] = predict(und)[0] - robot_mm[i]
    board_und = intrinsics.undistort(image_px) if intrinsics else image_px
    plain = meshes.loo_errors(board_und, robot_mm, plane_fit, None)
    lens, fit, smoothing = fit_all(image_px, robot_mm)
    und = lens.undistort(image_px) if lens else image_px
    report = {
        "pairs": n,
        "loo_rms_mm": round(meshes.rms(held_out), 5),
        "loo_max_mm": round(float(np.linalg.norm(held_out, axis=1).max()), 5),
        "homography_only_loo_rms_mm": round(meshes.rms(plain), 5),
        "loo_errors_mm": np.round(held_out, 5).tolist(),  # per pair: re-teach the worst
        "fit_rms_mm": round(meshes.rms(fit(und) - robot_mm), 5),
        "mesh": smoothing is not None,
        "plane_model": fit.model,
    }
    if intrinsics is not None:
        report["board_rms_px"] = round(intrinsics.rms_px, 4)
        report["board_views"] = intrinsics.views
        if lens is not intrinsics:
            report["radial_boards"] = [round(float(v), 5) for v in intrinsics.dist[:2]]
            report["radial_refined"] = [round(float(v), 5) for v in lens.dist[:2]]
    return Calibration(tuple(size), fit.H, lens, fit.mesh, image_px, robot_mm, report)
