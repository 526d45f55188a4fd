"""The camera: its geometry against OpenCV, and its frames against the slide's truth."""

from __future__ import annotations

import asyncio

import cv2
import numpy as np
import pytest
from scipy.stats import spearmanr

from labflow_sim.camera import CameraModel
from labflow_sim.render import LOOKS, Look, SimCamera, random_look


def test_projection_is_opencvs_model(camera):
    m = camera.model
    rng = np.random.default_rng(0)
    xyz = np.column_stack([rng.uniform(15, 105, 200), rng.uniform(10, 80, 200),
                           rng.uniform(0.5, 1.5, 200)])
    world = xyz * [1, 1, -1]
    ref, _ = cv2.projectPoints(world, m.rvec, m.t, m.K, m.dist)
    assert np.abs(ref.reshape(-1, 2) - m.project(xyz)).max() < 1e-6


def test_robot_pixel_round_trip_and_homography(camera):
    m = camera.model
    rng = np.random.default_rng(1)
    xy = rng.uniform([20, 15], [100, 75], (300, 2))
    uv = m.robot_to_pixel(xy)
    assert np.abs(m.pixel_to_robot(uv) - xy).max() < 1e-6
    # The homography maps the plane to undistorted pixels exactly.
    und = cv2.undistortPoints(uv.reshape(-1, 1, 2), m.K, m.dist, P=m.K,
                              criteria=(cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 50,
                                        1e-12)).reshape(-1, 2)
    hom = np.column_stack([xy, np.ones(len(xy))]) @ m.homography().T
    assert np.abs(hom[:, :2] / hom[:, 2:] - und).max() < 1e-4


def test_lens_distortion_and_tilt_are_visible(camera):
    """Robot -> pixel is not affine: undistorting and a homography are both needed."""
    m = camera.model
    gx, gy = np.meshgrid(np.linspace(15, 105, 12), np.linspace(15, 75, 8))
    xy = np.column_stack([gx.ravel(), gy.ravel()])
    uv = m.robot_to_pixel(xy)
    design = np.column_stack([xy, np.ones(len(xy))])
    affine, *_ = np.linalg.lstsq(design, uv, rcond=None)
    assert np.abs(design @ affine - uv).max() > 3.0  # pixels
    # The frame's scale: ~14 px/mm, the slide centred and wholly in view.
    assert 12 < np.linalg.norm(uv[1] - uv[0]) / (xy[1, 0] - xy[0, 0]) < 16
    corners = camera.robot_to_pixel(np.array([camera.slide.glass_mm[:2],
                                              camera.slide.glass_mm[2:]]))
    assert (corners > 0).all() and (corners < [1400, 900]).all()


def test_cached_pixel_rays_are_exact(camera):
    m = camera.model
    rng = np.random.default_rng(2)
    uv = np.column_stack([rng.integers(0, 1400, 500), rng.integers(0, 900, 500)])
    cached = m.pixel_rays[uv[:, 1], uv[:, 0]]
    assert np.abs(cached - m.normalised(uv.astype(float))).max() * m.K[0, 0] < 1e-3


def test_cameras_with_the_same_intrinsics_share_one_read_only_ray_map(camera):
    """A campaign makes a camera per slide; the per-pixel rays are built once for all."""
    m = camera.model
    again = CameraModel(m.config, look_at=(70.0, 40.0), plane_z=m.plane_z + 0.2)
    assert again.pixel_rays is m.pixel_rays  # another pose, the same lens
    assert not m.pixel_rays.flags.writeable
    other = CameraModel(m.config.model_copy(update={"focal_px": m.config.focal_px * 1.01}))
    assert other.pixel_rays is not m.pixel_rays
    uv = np.array([[700.0, 450.0], [10.0, 880.0]])
    got = other.pixel_rays[uv[:, 1].astype(int), uv[:, 0].astype(int)]
    assert np.abs(got - other.normalised(uv)).max() * other.K[0, 0] < 1e-3


def test_frames_are_bgr_uint8_like_an_opencv_capture(camera):
    frame = camera.frame()
    assert frame.shape == (900, 1400, 3) and frame.dtype == np.uint8
    assert frame.flags["C_CONTIGUOUS"]
    film = camera.slide.films[0]  # yellow-orange: red channel well above blue
    u, v = np.rint(camera.robot_to_pixel(film.center)).astype(int)
    b, g, r = frame[v - 3:v + 4, u - 3:u + 4].reshape(-1, 3).mean(0)
    assert r > g > b and r - b > 80


def _small(camera, **changes):
    """The session camera's config on a 400 x 300 sensor, for cheap extra cameras."""
    return camera.config.model_copy(update={"width": 400, "height": 300, **changes})


def test_rendering_is_deterministic_from_the_seeds(slide, camera):
    a = camera.frame(seed=5)
    assert np.array_equal(a, camera.frame(seed=5))
    assert not np.array_equal(a, camera.frame(seed=6))
    one, two = SimCamera(slide, _small(camera)), SimCamera(slide, _small(camera))
    assert np.array_equal(one.frame(seed=5), two.frame(seed=5))

    async def twice(cam):
        return await cam.capture(), await cam.capture()

    first, second = asyncio.run(twice(one))
    assert not np.array_equal(first, second)  # fresh noise per capture
    again = asyncio.run(twice(two))
    assert np.array_equal(first, again[0]) and np.array_equal(second, again[1])


def test_sensor_noise_is_configurable(slide, camera):
    quiet = SimCamera(slide, _small(camera, noise_sigma=0.0, shot_noise=0.0))
    normal = SimCamera(slide, _small(camera))
    loud = SimCamera(slide, _small(camera, noise_sigma=8.0))

    no_dust = Look(dust=0)

    def noise(cam):
        a, b = (cam.frame(seed=s, look=no_dust).astype(float) for s in (1, 2))
        return float(np.std(a - b))

    assert noise(quiet) < 0.5 < noise(normal) < noise(loud)


def test_masks_agree_with_the_rendered_frame(camera, labels, clean_frame):
    """Pixels the truth calls film look like film; pixels just outside look like glass."""
    glass_bgr = np.median(clean_frame[labels == 0].reshape(-1, 3), axis=0)
    dist = np.linalg.norm(clean_frame.astype(float) - glass_bgr, axis=-1)
    def grow(mask: np.ndarray, px: int) -> np.ndarray:
        return cv2.dilate(mask, np.ones((2 * px + 1, 2 * px + 1), np.uint8)) > 0

    for i in range(len(camera.slide.films)):
        mask = (labels == i + 1).astype(np.uint8)
        core = cv2.erode(mask, np.ones((5, 5), np.uint8)) > 0
        ring = grow(mask, 4) & ~grow(mask, 1)  # 2 to 4 px outside the truth
        assert core.sum() > 1000
        assert np.mean(dist[core] > 40) > 0.97, i
        assert np.mean(dist[ring] < 25) > 0.9, i
    # Every film is where the exact projection puts it.
    for i, f in enumerate(camera.slide.films):
        u, v = np.rint(camera.robot_to_pixel(f.center)).astype(int)
        assert labels[v, u] == i + 1
    assert set(np.unique(labels)) == set(range(len(camera.slide.films) + 1))


def test_colour_darkens_with_composition_and_shows_a_coffee_ring(camera, labels, clean_frame):
    grey = cv2.cvtColor(clean_frame, cv2.COLOR_BGR2GRAY).astype(float)
    films = camera.slide.films
    brightness = [np.median(grey[labels == i + 1]) for i in range(len(films))]
    assert spearmanr([f.composition for f in films], brightness).statistic < -0.9
    assert brightness[-1] < 45  # near-black
    darker = 0
    for f in films:
        ring_pt = f.center + (f.outline.radii[0] - f.ring_inset_mm) * np.array([1.0, 0.0])
        (ur, vr), (uc, vc) = np.rint(camera.robot_to_pixel(np.array([ring_pt, f.center])))
        darker += grey[int(vr), int(ur)] < grey[int(vc), int(uc)]
    assert darker >= 0.9 * len(films)


def test_looks_change_colours_and_light(camera):
    default = camera.frame(seed=1).astype(float).mean((0, 1))
    for name, look in LOOKS.items():
        if name == "default":
            continue
        other = camera.frame(seed=1, look=look).astype(float).mean((0, 1))
        assert np.abs(other - default).max() > 4, name
    a = random_look(np.random.default_rng(9))
    assert a == random_look(np.random.default_rng(9)) != random_look(np.random.default_rng(10))


def test_camera_model_is_configurable():
    from labflow_sim.camera import CameraConfig

    m = CameraModel(CameraConfig(width=640, height=480, focal_px=1600, distortion=(0,) * 5,
                                 tilt_deg=(0, 0), roll_deg=0), look_at=(0, 0), plane_z=0)
    centre = m.robot_to_pixel(np.array([0.0, 0.0]))
    assert centre == pytest.approx([319.5 + 6, 239.5 - 4])
    # An untilted, undistorted camera is a pure scale: robot X along image x, Y along y.
    step = m.robot_to_pixel(np.array([[1.0, 0.0], [0.0, 1.0]])) - centre
    assert step[0, 0] == pytest.approx(1600 / 250) and abs(step[0, 1]) < 1e-9
    assert step[1, 1] == pytest.approx(1600 * 1.002 / 250) and abs(step[1, 0]) < 1e-9
