"""The four-point probe on the simulated lab at hand-placed poses, as a recipe file.

This plugin's benchmarks and soaks (and tests) measure chosen poses through the full stack
(the engine, the Marlin, Keithley and LED drivers on their wires, the ``fourpoint`` effector)
with no vision models in the way; one builder writes that recipe for all of them.
"""

from __future__ import annotations

from collections.abc import Iterable
from pathlib import Path
from typing import Any

import yaml

from labflow.geometry import Pose

Offset = tuple[str, float, float, float]  # film, dx_mm, dy_mm, theta_deg from its centroid
SWEEP = {"v_start": -40, "v_stop": 40, "points": 40}  # the campaign's sweep, dark and lit


def offsets_from_centroids(targets: Iterable[tuple[str, Pose]], seed: int) -> list[Offset]:
    """Robot-frame poses as the hand-poses stage takes them: offsets from their films'
    centroids on the simulated slide ``seed``."""
    from labflow_sim.slide import Slide

    centroids = {f.id: f.centroid for f in Slide.generate(seed=seed).film_set().films}
    out: list[Offset] = []
    for film, p in targets:
        cx, cy = centroids[film]
        out.append((film, p.x - cx, p.y - cy, p.theta_deg))
    return out


def write_hand_poses_recipe(
    path: Path,
    name: str,
    offsets: Iterable[Offset],
    *,
    seed: int = 0,
    time_scale: float | None = None,
    mode: str = "buffered",
    home_on_open: bool = False,
    truth_dir: Path | None = None,
    effector_params: dict[str, Any] | None = None,
    segmenter: str | None = None,
) -> Path:
    """Write the recipe: hand-poses then measure, on a ``sim-lab`` of slide ``seed``.

    Offsets are kept to 1e-6 mm and 1e-4 degree. ``mode`` is the Keithley's sweep mode;
    ``time_scale`` None leaves the simulated clock unbounded.
    """
    lab: dict[str, Any] = {"seed": seed, "truth_maps": False}
    if truth_dir is not None:
        lab["truth_dir"] = str(truth_dir)
    motion: dict[str, Any] = {"port": "${lab.marlin}", "surface_z_mm": 1.0}
    if home_on_open:
        motion["home_on_open"] = True
    clock: dict[str, Any] = {"simulated": True}
    if time_scale is not None:
        clock["time_scale"] = time_scale
    effector: dict[str, Any] = {
        "plugin": "fourpoint",
        "devices": {"motion": "motion", "meter": "meter", "light": "light"},
    }
    if effector_params:
        effector["params"] = dict(effector_params)
    hand: dict[str, Any] = {
        "poses": [
            {"film": str(film), "dx_mm": round(float(dx), 6), "dy_mm": round(float(dy), 6),
             "theta_deg": round(float(theta), 4)}
            for film, dx, dy, theta in offsets
        ]
    }
    if segmenter is not None:
        hand["segmenter"] = segmenter
    recipe = {
        "name": name,
        "seed": seed,
        "clock": clock,
        "devices": {
            "lab": {"plugin": "sim-lab", "params": lab},
            "motion": {"plugin": "marlin", "params": motion},
            "meter": {"plugin": "keithley2400",
                      "params": {"resource": "${lab.keithley}", "mode": mode}},
            "light": {"plugin": "led-board", "params": {"port": "${lab.leds}"}},
        },
        "effector": effector,
        "pipeline": [
            {"stage": "hand-poses", "devices": {"lab": "lab"}, "params": hand},
            {"stage": "measure"},
        ],
    }
    path.write_text(yaml.safe_dump(recipe, sort_keys=False))
    return path
