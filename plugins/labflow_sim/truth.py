"""The simulator's truth on disk, for tests and benchmarks, and its event log.

A truth directory holds:

* ``slide.json``: the slide's config (enough to regenerate it) and every film's parameters,
  with its polygon in the robot frame;
* ``maps.npz``: the rasters (label, thickness_um, g_ph_S, g_dark_S, surface_z_mm) and the
  raster frame (``origin_mm`` of cell (0, 0)'s centre, ``mm_per_px``);
* ``camera.json`` and ``labels.png`` (16-bit film labels in the camera's frame), when a camera
  is given;
* ``events.jsonl``: what happened to the slide (damage, injected faults), one JSON per line;
* ``bench.json`` (written by the lab): the bench's errors as drawn, and each slide exchange;
* ``contacts.jsonl`` (written by the lab): one line per touchdown, what it really did
  (:func:`contact_line`).
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path
from typing import Any

import numpy as np

from labflow_sim.slide import Slide, SlideConfig


def label_checksum(slide: Slide) -> str:
    return hashlib.sha256(slide.maps.label.tobytes()).hexdigest()[:16]


def dump_truth(slide: Slide, out_dir: str | Path, camera: Any = None, maps: bool = True) -> Path:
    """Write the slide's truth (and, given a ``SimCamera``, the camera's) to ``out_dir``.

    ``maps=False`` leaves out ``maps.npz`` (about 2 s to compress for the default slide).
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    doc = {
        "config": slide.config.model_dump(mode="json"),
        "frame": "robot: X, Y in mm aligned with image x right, y down; Z in mm, up",
        "glass_mm": list(slide.glass_mm),
        "surface": {
            "z0_mm": slide.surface.z0,
            "slope_mm": list(slide.surface.slope),
            "bow_mm": slide.surface.bow,
            "p2p_mm": slide.surface.p2p_mm,
        },
        "label_checksum": label_checksum(slide),
        "films": [f.summary() for f in slide.films],
        "damage": [e.__dict__ for e in slide.damage],
    }
    (out / "slide.json").write_text(json.dumps(doc, indent=1))
    if maps:
        _dump_maps(slide, out)
    if camera is not None:
        import cv2

        (out / "camera.json").write_text(json.dumps(camera.model.truth(), indent=1))
        cv2.imwrite(str(out / "labels.png"), camera.label_image())
    return out


def _dump_maps(slide: Slide, out: Path) -> None:
    m = slide.maps
    film = m.label > 0
    dark = np.concatenate([[0.0], [f.dark_ratio for f in slide.films]])[m.label]
    pts = m.cell_centers(slice(0, m.shape[0]), slice(0, m.shape[1]))
    np.savez_compressed(
        out / "maps.npz",
        label=m.label,
        thickness_um=m.thickness_um,
        g_ph_S=np.where(film, m.g_ph_s, 0).astype(np.float32),
        g_dark_S=np.where(film, m.g_ph_s * dark, 0).astype(np.float32),
        surface_z_mm=slide.surface.z(pts[..., 0], pts[..., 1]).astype(np.float32),
        origin_mm=np.array(m.frame.origin),
        mm_per_px=np.array(m.frame.mm_per_px),
    )


def load_slide(truth_dir: str | Path) -> Slide:
    """Regenerate the slide a truth directory describes, and check it is the same slide."""
    path = Path(truth_dir) / "slide.json"
    try:
        doc = json.loads(path.read_text())
        config = SlideConfig.model_validate(doc["config"])
    except (OSError, ValueError, KeyError) as exc:
        raise ValueError(f"{path}: not a slide truth file ({exc})") from None
    slide = Slide.generate(config)
    if label_checksum(slide) != doc.get("label_checksum"):
        raise ValueError(f"{path}: this version of the simulator draws a different slide")
    return slide


def contact_line(slide: Slide, probe_mm: float, touch: dict, film_id: str | None = None,
                 pose: int | None = None) -> dict[str, Any]:
    """One touchdown's truth (``contacts.jsonl``), from the gantry's record of it.

    ``film``, ``pose``: the film and pose labflow measured there, when known (the run's
    measurement); else the film under the intended midpoint (then under the actual one, then
    the nearest) and no pose. ``actual`` is on the slide as it was imaged. ``poor`` is the
    contact as it was when the probe lifted (pressing further may have fixed it).
    """
    actual, intended, contact = touch["actual"], touch["intended"], touch["contact"]
    mid = np.array([actual.x, actual.y])
    by_id = {f.id: f for f in slide.films}
    film = by_id.get(film_id) if film_id else None
    film = film or slide.film_at(intended.x, intended.y) or slide.film_at(actual.x, actual.y)
    if film is None:
        film = min(slide.films, key=lambda f: float(np.linalg.norm(f.center - mid)))
    a, b = actual.endpoints(probe_mm)
    return {
        "t_sim": touch["t_sim"],
        "film": film.id,
        "pose": pose,
        "intended": intended.as_list(),
        "actual": actual.as_list(),
        "film_offset_true": (mid - film.region.centroid()).tolist(),
        "edge_margin_mm": film.region.clearance(a, b),
        "overtravel_mm": touch["overtravel_mm"],
        "contact_ohm": contact.ohm,
        "poor": contact.poor,
        "poor_at_touchdown": touch["poor_at_touchdown"],
    }


class ContactsFile:
    """``contacts.jsonl``: appended one line at a time, read back whole."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        self.path.unlink(missing_ok=True)

    def append(self, line: dict[str, Any]) -> None:
        with self.path.open("a") as fh:
            fh.write(json.dumps(line) + "\n")

    def lines(self) -> list[dict[str, Any]]:
        if not self.path.exists():
            return []
        return [json.loads(t) for t in self.path.read_text().splitlines() if t.strip()]


class TruthLog:
    """Append-only event log: written to ``events.jsonl`` when given a path, else kept in memory.

    The simulated devices record here what a real bench would never tell you: damage done to
    a film, faults injected on a wire. With a path the file is the log, read back on demand, so
    a day-long campaign's tens of thousands of events do not stay in memory.
    """

    def __init__(self, path: str | Path | None = None) -> None:
        self.path = Path(path) if path else None
        self._events: list[dict[str, Any]] = []

    @property
    def events(self) -> list[dict[str, Any]]:
        """Every event so far, oldest first (as JSON gives it back, when written to a file)."""
        if self.path is None:
            return list(self._events)
        if not self.path.exists():
            return []
        with self.path.open() as fh:
            return [json.loads(line) for line in fh if line.strip()]

    def keep_in_memory(self) -> None:
        """Read the file back and keep the log in memory from now on (before it is deleted)."""
        self._events, self.path = self.events, None

    def record(self, kind: str, t_sim: float, **data: Any) -> dict[str, Any]:
        event = {"kind": kind, "t_sim": t_sim, **data}
        if self.path:
            with self.path.open("a") as fh:
                fh.write(json.dumps(event) + "\n")
        else:
            self._events.append(event)
        return event
