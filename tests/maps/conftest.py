"""Shared pieces for the maps tests: hand-made films and one real small run."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from labflow.geometry import DEFAULT_RULES, MaskRegion, PixelFrame, Pose, check_contacts
from labflow.protocols import Film, Measurement
from labflow_fourpoint.bench.simrecipe import SWEEP, write_hand_poses_recipe


def _disc_film(film_id: str = "F", radius_mm: float = 3.0, centre=(10.0, 20.0),
              mm_per_px: float = 0.1, metadata: dict | None = None) -> Film:
    """A round film as a mask region in the robot frame."""
    n = int(np.ceil(radius_mm / mm_per_px)) + 2
    offsets = np.arange(-n, n + 1) * mm_per_px
    xx, yy = np.meshgrid(offsets, offsets)
    frame = PixelFrame((centre[0] - n * mm_per_px, centre[1] - n * mm_per_px), mm_per_px)
    region = MaskRegion(np.hypot(xx, yy) <= radius_mm, frame)
    return Film(film_id, region, centre, dict(metadata or {}))


def _reading(film: str, index: int, pose: Pose, value: float, status: str = "measured",
            valid: bool = True) -> Measurement:
    return Measurement(film, index, pose, status, valid, fields={"g_ph_S": value})


def _three_contacts(centre=(10.0, 20.0)) -> list[Pose]:
    """Three parallel, valid contacts across a 3 mm disc at ``centre``."""
    cx, cy = centre
    return [Pose(cx, cy + dy, 10.0) for dy in (-1.2, 0.0, 1.2)]


@pytest.fixture
def disc_film():
    """``disc_film(id, radius_mm, centre, mm_per_px, metadata)``: a round mask film."""
    return _disc_film


@pytest.fixture
def reading():
    """``reading(film, index, pose, value, status, valid)``: one g_ph_S measurement."""
    return _reading


@pytest.fixture
def three_contacts():
    """``three_contacts(centre)``: three valid parallel contacts across a 3 mm disc."""
    return _three_contacts


def _crossing_pose(film, region):
    """A valid contact through the middle of the film's defect, if one fits."""
    c = film.defect.center
    for yaw in np.linspace(0, 44, 12):
        pose = Pose(float(c[0]), float(c[1]), float(yaw))
        if all(check_contacts([pose], region, DEFAULT_RULES)):
            return pose
    return None


def plan_small_run(seed: int = 0) -> tuple[list[dict], list[tuple[str, float, float, float]]]:
    """Hand poses for six films of the seed's slide: one defect film with a contact straight
    through its defect, five clean films across the compositions, up to 3 contacts each.
    Returns the poses (robot frame) and the recipe's offsets (film, dx, dy, theta)."""
    from labflow_maps.bench.flags import spread_poses
    from labflow_sim.slide import Slide

    slide = Slide.generate(seed=seed)
    rng = np.random.default_rng(5)
    planned: list[dict] = []
    defects = [f for f in slide.films if f.defect is not None]
    clean = [f for f in slide.films if f.defect is None]
    # Every sixth film first, so the picks spread across the compositions.
    clean = [f for _, f in sorted(enumerate(clean), key=lambda t: (t[0] % 6, t[0]))]
    n_clean = 0
    for f in defects + clean:
        first = []
        if f.defect is not None:
            if planned:
                continue
            cross = _crossing_pose(f, f.region)
            if cross is None:
                continue
            first = [cross]
        elif n_clean == 5:
            break
        extra = [p for p in spread_poses(f.region, f.center, f.outline.r_max, 3, rng)
                 if all(check_contacts(first + [p], f.region, DEFAULT_RULES))]
        poses = (first + extra)[:3]
        if len(poses) < 2:
            continue
        n_clean += f.defect is None
        planned += [{"film": f.id, "pose": p, "defect": f.defect is not None} for p in poses]
    assert planned and planned[0]["defect"], "no defect film a contact can cross"
    centres = {f.id: f.center for f in slide.films}
    offsets = [(p["film"], round(p["pose"].x - centres[p["film"]][0], 4),
                round(p["pose"].y - centres[p["film"]][1], 4), round(p["pose"].theta_deg, 3))
               for p in planned]
    return planned, offsets


@pytest.fixture(scope="session")
def small_run(tmp_path_factory) -> tuple[Path, list[dict]]:
    """A real run on the simulated lab: 6 films, about 15 contacts (a few seconds)."""
    tmp = tmp_path_factory.mktemp("maps-run")
    planned, poses = plan_small_run()
    recipe = write_hand_poses_recipe(
        tmp / "maps-small.yaml", "maps-small", poses, time_scale=1000,
        effector_params=SWEEP, segmenter="sim-truth")
    out = tmp / "run"
    proc = subprocess.run([sys.executable, "-m", "labflow", "run", str(recipe), "--out", str(out)],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr[-2000:]
    return out, planned
