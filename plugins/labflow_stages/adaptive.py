"""Adaptive contacts for the `measure` stage: a contact policy adds contacts where they help.

Once every planned contact of a film is committed (measured or skipped), the recipe's contact
policy (:class:`~labflow.protocols.ContactPolicy`) sees the film, its measurements and the
slide's other films so far, and returns the extra poses it wants, at most ``max_extra``. It
places them with a placer that asks the recipe's pose predictor for poses around the
contacts already on the film (:func:`labflow.placing.place_extra`).

Each returned pose is judged again here, on the film's region and against every contact on
the film, with the effector's contact rules (the core defaults when it declares none); a pose
that fails is dropped with a warning. The survivors are kept in the store as the film's next
pose indices, with the decision (even when it is "none"), before any is touched: a resumed run
measures each exactly once and never asks again for a decided film. The rest of the slide's
path is then re-planned with the plan's own planner (``Plan.replan``), from the contact just
measured.
"""

from __future__ import annotations

import logging
from collections import Counter
from collections.abc import Sequence
from typing import Annotated, Any

from pydantic import BaseModel, ConfigDict, Field, ValidationError

from labflow.checks import PluginRef
from labflow.errors import UsageError, first_problem
from labflow.geometry import DEFAULT_RULES, ContactRules, Pose, check_contact
from labflow.placing import PredictorsByScale, place_extra
from labflow.plugins import UnknownPluginError, instantiate, params_model
from labflow.protocols import (
    ContactPolicy,
    Film,
    FilmEvidence,
    HasContactRules,
    Measurement,
    Plan,
    Target,
)

log = logging.getLogger("labflow.adaptive")


class AdaptiveParams(BaseModel):
    model_config = ConfigDict(extra="forbid")
    policy: Annotated[str, PluginRef("contact_policy", options="options")] = Field(
        description="a registered contact policy")
    max_extra: int = Field(3, ge=1, le=20, description="extra contacts per film, at most")
    predictor: Annotated[str, PluginRef("pose_predictor", options="predictor_options")] = Field(
        "sdcnn", description="places the extra contacts around those already on the film")
    predictor_options: dict[str, Any] = Field(
        default_factory=dict,
        description="the predictor's own parameters but mm_per_px (each crop's own)")
    options: dict[str, Any] = Field(default_factory=dict, description="the policy's parameters")


class Adaptive:
    """The run's contact policy and placer; :meth:`slide` starts one plan's bookkeeping."""

    def __init__(self, params: AdaptiveParams, ctx: Any) -> None:
        self.p, self.ctx = params, ctx
        self.policy: ContactPolicy = _make(ctx.registry, "contact_policy", params.policy,
                                           params.options, "adaptive policy")
        effector_rules = (ctx.effector.rules if isinstance(ctx.effector, HasContactRules)
                          else None)
        self.rules: ContactRules = effector_rules or DEFAULT_RULES
        _check(ctx.registry, "pose_predictor", params.predictor, params.predictor_options,
               "adaptive predictor")
        self._predictor = PredictorsByScale(
            lambda options: _make(ctx.registry, "pose_predictor", params.predictor, options,
                                  "adaptive predictor"), params.predictor_options)

    def slide(self, plan: Plan, targets: Sequence[Target], done: set[tuple[str, int]],
              films: dict[tuple[str, str], Film], refusals: dict[tuple[str, int], str]
              ) -> SlideAdaptive:
        return SlideAdaptive(self, plan, targets, done, films, refusals)

    def place(self, film: Film, n: int, fixed: Sequence[Pose]) -> list[Pose]:
        """Up to ``n`` poses (robot mm) valid on ``film`` around the ``fixed`` contacts."""
        if n <= 0 or film.crop is None or film.crop_frame is None:
            return []
        placement = place_extra(self._predictor(film.crop_frame.mm_per_px), film, n,
                                list(fixed), self.rules)
        for note in placement.notes:
            log.info("film %s, extra contacts: %s", film.id, note)
        return list(placement.poses)


class SlideAdaptive:
    """One plan's films: which are decided, what is measured, and the extra targets."""

    def __init__(self, owner: Adaptive, plan: Plan, targets: Sequence[Target],
                 done: set[tuple[str, int]], films: dict[tuple[str, str], Film],
                 refusals: dict[tuple[str, int], str]) -> None:
        self.owner, self.ctx, self.plan, self.batch = owner, owner.ctx, plan, plan.batch
        self.films = {fid: f for (batch, fid), f in films.items() if batch == plan.batch}
        self.refusals = refusals
        self.targets: dict[str, list[Target]] = {}
        for t in targets:
            self.targets.setdefault(t.film, []).append(t)
        decided = self.ctx.extra_targets(self.batch)
        self.decided = set(decided)
        self.extras = {(f, i) for f, indices in decided.items() for i in indices}
        self.left = Counter(t.film for t in targets if (t.film, t.index) not in done)
        self.contacts: dict[str, list[Measurement]] = {}  # committed, by film
        if done:  # a resumed run: what earlier sessions committed is evidence too
            for m in self.ctx.committed(self.batch):
                self.contacts.setdefault(m.film, []).append(m)

    def is_extra(self, target: Target) -> bool:
        return (target.film, target.index) in self.extras

    def resume(self, queue: list[Target]) -> list[Target]:
        """A resumed plan: decide the films left complete but undecided, then re-plan what is
        left if any extra contact is in it."""
        for film in [f for f in self.targets if self.left[f] == 0]:
            queue = queue + self._decide(film)
        if any(self.is_extra(t) for t in queue):
            queue = self.replan(self.plan.start, queue)
        return queue

    def measured(self, target: Target, m: Measurement) -> list[Target]:
        """Note a committed contact; when it completes its film, the extra targets the policy
        adds there (kept in the store already), else []."""
        self.contacts.setdefault(target.film, []).append(m)
        self.left[target.film] -= 1
        if self.left[target.film] > 0:
            return []
        return self._decide(target.film)

    def replan(self, here: Pose, queue: list[Target]) -> list[Target]:
        """The rest of the path from ``here`` by the plan's planner (as is without one)."""
        if self.plan.replan is None or len(queue) < 2:
            return queue
        try:
            return list(self.plan.replan(here, queue))
        except Exception as exc:  # the path only costs time: never lose a contact over it
            log.warning("slide %s: could not re-plan the path (%s); extras go last",
                        self.batch, exc)
            return queue

    async def publish(self, added: list[Target], here: Pose, queue: list[Target]) -> None:
        await self.ctx.publish("extra_targets", batch=self.batch, film=added[0].film,
                               targets=added, here=here, path=queue)

    def _decide(self, film_id: str) -> list[Target]:
        film = self.films.get(film_id)
        if film_id in self.decided or film is None:
            return []
        p = self.owner.p
        fixed = [t.pose for t in self.targets.get(film_id, [])
                 if not self.refusals.get((t.film, t.index))]
        evidence = FilmEvidence(
            film, tuple(self.contacts.get(film_id, ())),
            tuple((self.films[f], tuple(ms)) for f, ms in self.contacts.items()
                  if f != film_id and f in self.films),
            self.batch)
        try:
            wanted = self.owner.policy.extra_contacts(
                evidence, lambda n: self.owner.place(film, n, fixed), p.max_extra)
        except UsageError:
            raise  # a recipe problem (a predictor that cannot take fixed contacts): say so
        except Exception as exc:
            log.warning("film %s: contact policy '%s' failed (%s): no extra contacts",
                        film_id, p.policy, exc)
            wanted = []
        poses = self._judged(film, list(wanted or [])[:p.max_extra], fixed)
        added = self.ctx.append_targets(self.batch, film_id, poses)
        self.refusals.update({(t.film, t.index): "" for t in added})  # judged just above
        self.decided.add(film_id)
        self.extras |= {(t.film, t.index) for t in added}
        self.targets.setdefault(film_id, []).extend(added)
        self.left[film_id] += len(added)
        self.ctx.add_total(len(added))
        return added

    def _judged(self, film: Film, poses: list[Any], fixed: list[Pose]) -> list[Pose]:
        """The poses that pass the core check on the film and against every contact there."""
        kept: list[Pose] = []
        for pose in poses:
            if not isinstance(pose, Pose) or not pose.is_finite():
                log.warning("film %s: the policy gave %r, not a finite pose: dropped",
                            film.id, pose)
                continue
            verdict = check_contact(pose, film.region, fixed + kept, self.owner.rules)
            if verdict:
                kept.append(pose)
            else:
                log.warning("film %s: extra pose %s dropped: %s", film.id, pose, verdict.reason)
        return kept


def _check(registry: Any, kind: str, name: str, params: dict[str, Any], what: str) -> None:
    """Refuse params that the plugin's ``Params`` refuses, before the first contact."""
    try:
        model = params_model(registry.get(kind, name))
        if model is not None:
            model.model_validate(dict(params))
    except (UnknownPluginError, ValidationError) as exc:
        raise _one_line(exc, name, what) from None


def _make(registry: Any, kind: str, name: str, params: dict[str, Any], what: str) -> Any:
    """A plugin instance from its factory, any problem as one line naming it."""
    try:
        return instantiate(registry.get(kind, name), dict(params))
    except (UnknownPluginError, ValidationError) as exc:
        raise _one_line(exc, name, what) from None
    except TypeError as exc:
        raise UsageError(f"{what} '{name}': {exc}") from None


def _one_line(exc: Exception, name: str, what: str) -> UsageError:
    if isinstance(exc, ValidationError):
        return UsageError(f"{what} '{name}': {first_problem(exc, where='options')}")
    return UsageError(f"{what}: {exc}")
