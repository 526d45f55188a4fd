"""The `measure` stage: visit every planned target with the recipe's end effector.

Before touchdown each pose is checked with the core contact check against its film's region
and the contacts already accepted on that film; a pose that fails is never touched and is
stored as skipped with its reason; so is every pose of a plan that carries a ``refusal`` (a
slide that could not be registered on the bed). Targets with a committed measurement (a
resumed run) are skipped without moving. An effector with ``prepare_plan(poses)`` is handed
the poses still to measure that the check accepts, before the first of them (the fourpoint
probe's touch-off height map). :class:`~labflow.protocols.Unplaced` items (contacts asked for
that no pose fitted) are kept with the batch's targets, so ``summary.json`` counts them. After
a plan's last target, an effector with ``plan_done(batch)`` hears that its slide is done.

With ``adaptive: {policy: NAME, max_extra: N}`` a contact policy
(:class:`~labflow.protocols.ContactPolicy`) is asked, once a film's planned contacts are all
committed, for extra contacts there (:mod:`labflow_stages.adaptive`). They are kept in the
store before any of them is touched, and the rest of the path is re-planned with them.
"""

from __future__ import annotations

from collections.abc import AsyncIterator, Awaitable, Callable
from typing import Any

from pydantic import BaseModel, ConfigDict, Field

from labflow.geometry import Pose, check_contact
from labflow.protocols import (
    Film,
    FilmSet,
    HasContactRules,
    Measurement,
    Plan,
    Target,
    Unplaced,
)
from labflow_stages.adaptive import Adaptive, AdaptiveParams


class MeasureParams(BaseModel):
    model_config = ConfigDict(extra="forbid")
    adaptive: AdaptiveParams | None = Field(
        None, description="extra contacts where a contact policy asks for them (off: none)")


class MeasureStage:
    """Consumes :class:`FilmSet` and :class:`Plan` items; emits each stored Measurement."""

    Params = MeasureParams

    def __init__(self, adaptive: AdaptiveParams | dict[str, Any] | None = None) -> None:
        self.adaptive = (None if adaptive is None
                         else AdaptiveParams.model_validate(adaptive))

    def describe(self, graph: Any) -> str:
        eff = graph.recipe.effector
        what = f"each target with {eff.plugin}" if eff else "no effector declared"
        a = self.adaptive
        return what + (f", up to {a.max_extra} extra per film ({a.policy})" if a else "")

    def estimate_s(self, graph: Any) -> float | None:
        per_contact = graph.effector_estimate_s()
        count = graph.planned_contacts
        if per_contact is None or not count:
            return None
        return per_contact * count

    async def run(
        self,
        ctx: Any,
        inbox: AsyncIterator[Any] | None,
        emit: Callable[[Any], Awaitable[None]],
    ) -> None:
        if ctx.effector is None:
            raise ValueError("the measure stage needs an 'effector' in the recipe")
        if inbox is None:
            raise ValueError("the measure stage needs an upstream stage that plans targets")
        adaptive = Adaptive(self.adaptive, ctx) if self.adaptive else None
        films: dict[tuple[str, str], Film] = {}
        unplaced: dict[str, list[Unplaced]] = {}  # by batch, until its plan arrives
        async for item in inbox:
            if isinstance(item, FilmSet):
                await self._add_films(ctx, item.batch, item.films, item.image, films)
            elif isinstance(item, Unplaced):
                unplaced.setdefault(item.batch, []).append(item)
            elif isinstance(item, Plan):
                if item.films:
                    await self._add_films(ctx, item.batch, item.films, None, films)
                await self._measure_plan(ctx, item, films, unplaced.pop(item.batch, []), emit,
                                         adaptive)

    async def _add_films(
        self, ctx: Any, batch: str, new: list[Film], image: Any, films: dict[tuple[str, str], Film]
    ) -> None:
        fresh = [f for f in new if (batch, f.id) not in films]
        if not fresh:
            return
        ctx.record_films(batch, fresh)
        films.update({(batch, f.id): f for f in fresh})
        await ctx.publish("films", batch=batch, films=fresh, image=image)

    async def _measure_plan(
        self,
        ctx: Any,
        plan: Plan,
        films: dict[tuple[str, str], Film],
        unplaced: list[Unplaced],
        emit: Callable[[Any], Awaitable[None]],
        adaptive: Adaptive | None = None,
    ) -> None:
        targets = ctx.record_targets(plan.batch, plan.targets, unplaced)
        done = ctx.done(plan.batch)
        ctx.add_total(len(targets) - len(done))
        rules = ctx.effector.rules if isinstance(ctx.effector, HasContactRules) else None
        # Judged for every target, done or not and in order, so a resumed run accepts the same
        # poses; judged before anything moves, so preparing touches only poses that may be.
        accepted: dict[str, list[Pose]] = {}
        refusals = {(t.film, t.index): plan.refusal or _refusal(
                        t, films.get((plan.batch, t.film)), accepted, rules)
                    for t in targets}
        slide = None
        if adaptive is not None and not plan.refusal:
            slide = adaptive.slide(plan, targets, done, films, refusals)
        await ctx.publish(
            "plan",
            batch=plan.batch,
            targets=targets,
            start=plan.start,
            contact_mm=rules.contact_length if rules else None,
            stage="measure",
            extras=sorted(slide.extras) if slide else [],
        )
        todo = [t.pose for t in targets
                if not refusals[t.film, t.index] and (t.film, t.index) not in done]
        prepare = getattr(ctx.effector, "prepare_plan", None)
        if prepare is not None and todo:
            await ctx.checkpoint()
            await prepare(todo)  # e.g. a touch-off height map of this slide
        queue = [t for t in targets if (t.film, t.index) not in done]
        if slide is not None and done:  # a resumed run: films left undecided, extras pending
            queue = slide.resume(queue)
        while queue:
            target = queue.pop(0)
            film = films.get((plan.batch, target.film))
            await ctx.checkpoint()
            refusal = refusals[target.film, target.index]
            if refusal:
                m = Measurement(
                    film=target.film,
                    pose_index=target.index,
                    pose=target.pose,
                    status="skipped",
                    valid=False,
                    reason=refusal,
                )
            else:
                m = await ctx.effector.measure(film, target.pose, target.index)
            if slide is not None:
                m.adaptive = slide.is_extra(target)
            await ctx.record(plan.batch, m)
            if slide is not None:
                # At once, with nothing awaited since the record: the analysis of a film that
                # gets extra contacts waits for them.
                added = slide.measured(target, m)
                if added:
                    queue = slide.replan(target.pose, queue + added)
                    await slide.publish(added, target.pose, queue)
            await emit(m)
        done_hook = getattr(ctx.effector, "plan_done", None)
        if done_hook is not None:  # an effector that keeps per-slide state (a reference)
            await done_hook(plan.batch)
        # The slide is done: let its films (regions, crops) go, or a campaign grows per slide.
        for key in [key for key in films if key[0] == plan.batch]:
            del films[key]


def _refusal(target: Target, film: Film | None, accepted: dict[str, list[Pose]], rules: Any) -> str:
    """'' when the pose may be touched, else the reason it must not be."""
    if film is None:
        return f"film '{target.film}' is not known"
    if rules is None:
        return ""
    others = accepted.setdefault(target.film, [])
    verdict = check_contact(target.pose, film.region, others, rules)
    if verdict:
        others.append(target.pose)
        return ""
    return verdict.reason
