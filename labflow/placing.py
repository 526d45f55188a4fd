"""Contacts placed on films through any pose predictor, in the robot frame.

A :class:`~labflow.protocols.PosePredictor` works on a film's ``crop`` (pixels); a stage wants
robot-frame poses that pass the core check on the film's own region. :func:`place_on_films`
does the round trip for a batch of films (the ``predict_poses`` stage), :func:`place_extra`
for more contacts on one film beside those it already holds (an adaptive policy's extras):
fixed robot-frame poses go to the crop's pixels, the predictor places new ones around them,
and the new ones come back to mm and are judged again on the film's region, against the fixed
ones too. Whatever was asked for and not placed is counted, with why.
"""

from __future__ import annotations

import inspect
import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

from labflow.errors import UsageError
from labflow.geometry import ContactRules, Pose, check_contacts
from labflow.protocols import Film, Unplaced


class PredictorsByScale:
    """One pose predictor per crop scale (mm per px), each made on first use by ``make`` from
    ``options`` plus that ``mm_per_px``: a predictor frames crops in its own canonical pixels,
    and making one loads its weights, so each scale's is made once per run."""

    def __init__(self, make: Callable[[dict[str, Any]], Any], options: Mapping[str, Any]
                 ) -> None:
        self.make, self.options = make, dict(options)
        self._made: dict[float, Any] = {}

    def __call__(self, mm_per_px: float) -> Any:
        scale = float(mm_per_px)
        if scale not in self._made:
            self._made[scale] = self.make({**self.options, "mm_per_px": scale})
        return self._made[scale]


NO_CROP = "film has no crop"
FAILED_ON_REGION = "failed on the film's region"
NO_ROOM = "no room on film"


@dataclass
class Placement:
    """One film's placed contacts (robot mm, in order) and what could not be placed.

    Each pose passes :func:`~labflow.geometry.check_contacts` on the film's region, clear of
    the fixed poses and of the poses before it. ``shortfall`` lists ``(count, reason)`` for the
    contacts asked for but not placed, in the order their indices follow the placed ones.
    """

    poses: list[Pose]
    notes: list[str] = field(default_factory=list)
    shortfall: list[tuple[int, str]] = field(default_factory=list)

    @property
    def unplaced(self) -> int:
        return sum(count for count, _ in self.shortfall)

    def unplaced_items(self, film: str, first: int = 0, batch: str = "0") -> list[Unplaced]:
        """The shortfall as :class:`~labflow.protocols.Unplaced` items: the placed poses take
        contact indices ``first``, ``first + 1``, ..., the unplaced ones those after."""
        items, start = [], first + len(self.poses)
        for count, reason in self.shortfall:
            items.append(Unplaced(film, tuple(range(start, start + count)), reason, batch))
            start += count
        return items


def takes_fixed(predictor: Any) -> bool:
    """Whether the predictor's ``predict`` accepts fixed contacts."""
    try:
        params = inspect.signature(predictor.predict).parameters
    except (TypeError, ValueError):
        return False
    return "fixed" in params or any(p.kind is p.VAR_KEYWORD for p in params.values())


def predict_on_crops(
    predictor: Any, crops: Sequence[Any], k: int,
    fixed: Sequence[Sequence[Pose]] | None = None,
) -> list[tuple[list[Pose], list[str]]]:
    """Each crop's poses (its pixels) and notes, from any pose predictor.

    ``fixed`` (per crop, its pixels) is passed only to a predictor that takes it; asking one
    that does not to place beside fixed contacts is a :class:`UsageError`.
    """
    if fixed is not None and not takes_fixed(predictor):
        if any(len(f) for f in fixed):
            name = getattr(predictor, "name", None) or "the pose predictor"
            raise UsageError(f"pose predictor '{name}' cannot place contacts beside fixed "
                             "ones: its predict() takes no 'fixed' argument")
        fixed = None
    extra = {} if fixed is None else {"fixed": [list(f) for f in fixed]}
    # labflow's own predictors also explain what they could not fit.
    if hasattr(predictor, "predict_detailed"):
        return [(r.poses, list(r.notes))
                for r in predictor.predict_detailed(list(crops), k, **extra)]
    return [(list(poses), []) for poses in predictor.predict(list(crops), k, **extra)]


def place_on_films(
    predictor: Any, films: Sequence[Film], k: int, rules: ContactRules | None = None,
    fixed_mm: Sequence[Sequence[Pose]] | None = None,
) -> list[Placement]:
    """Up to k new robot-frame contacts per film, beside its ``fixed_mm`` ones if given.

    ``rules`` (mm) judge the poses on each film's region; by default the predictor's own.
    Films without a crop get none. The predictor must work at the crops' scale.
    """
    rules = rules or getattr(predictor, "rules", None) or ContactRules()
    held = [list(f) for f in fixed_mm] if fixed_mm is not None else [[] for _ in films]
    if len(held) != len(films):
        raise UsageError(f"fixed contacts are given for {len(held)} film(s), not {len(films)}")
    out: list[Placement | None] = []
    todo = []
    for i, film in enumerate(films):
        if film.crop is None or film.crop_frame is None:
            out.append(Placement([], [f"{NO_CROP}: no poses predicted"], [(k, NO_CROP)]))
            continue
        _check_scale(predictor, film)
        out.append(None)
        todo.append(i)
    if todo:
        crops = [films[i].crop for i in todo]
        fixed_px = None if fixed_mm is None else [
            [films[i].crop_frame.pose_to_px(p) for p in held[i]] for i in todo]
        results = predict_on_crops(predictor, crops, k, fixed_px)
        for i, (crop_poses, notes) in zip(todo, results, strict=True):
            out[i] = _judge(films[i], crop_poses, notes, k, rules, held[i])
    return [p for p in out if p is not None]


def place_extra(
    predictor: Any, film: Film, n: int, fixed_mm: Sequence[Pose],
    rules: ContactRules | None = None,
) -> Placement:
    """Up to ``n`` more contacts on ``film`` (robot mm), clear of ``fixed_mm`` and each other.

    ``fixed_mm`` are the film's contacts so far (robot frame); they are never returned.
    """
    return place_on_films(predictor, [film], n, rules, [list(fixed_mm)])[0]


def _judge(film: Film, crop_poses: Sequence[Pose], notes: list[str], k: int,
           rules: ContactRules, fixed: Sequence[Pose]) -> Placement:
    """Crop poses to mm, kept where they pass on the film's own region beside ``fixed``.

    Poses past the k asked for are ignored, so the counts add up to k.
    """
    poses = [film.crop_frame.pose_to_mm(p) for p in crop_poses[:k]]
    # The crop is a resampled picture of the film: judge again on its own region.
    verdicts = check_contacts(poses, film.region, rules, fixed=fixed)
    kept = [p for p, v in zip(poses, verdicts, strict=True) if v]
    notes = list(notes)
    if len(kept) < len(poses):
        notes.append(f"{len(poses) - len(kept)} pose(s) failed on the film's region")
    shortfall = [(count, reason) for count, reason in
                 ((len(poses) - len(kept), FAILED_ON_REGION), (k - len(poses), NO_ROOM))
                 if count > 0]
    return Placement(kept, notes, shortfall)


def _check_scale(predictor: Any, film: Film) -> None:
    scale = getattr(predictor, "mm_per_px", None)
    crop = float(film.crop_frame.mm_per_px)
    if isinstance(scale, (int, float)) and not math.isclose(scale, crop, rel_tol=1e-9):
        raise UsageError(f"film {film.id}: its crop is at {crop:g} mm/px but the pose "
                         f"predictor works at {scale:g} mm/px")
