"""The common part of a contact end effector: its roles, its contact rules, one contact's steps.

A contact effector puts something on the film at a pose and measures there. Subclasses of
:class:`ContactEffector` declare

* ``roles``: each device role they need, with the protocol the device must satisfy (checked
  by ``labflow check`` before anything opens, see :mod:`labflow.roles`, and again, for
  presence, when the effector is made);
* ``Params``: a :class:`ContactParams` model, whose contact rules (contact length, edge
  clearance, separation, yaw range) become ``self.rules``;
* ``in_contact`` and ``result``: what they do while the contact is made, and the measurement.

:meth:`ContactEffector.measure` runs the rest: the core contact check (a pose that fails is
never touched and is stored as skipped with its reason), home a positioner that lost its
position, move, touch down (a failed touchdown lifts and is stored as failed), the subclass's
work, lift. An effector that works without touching (``touches_down = False``) only moves.

Dry-run estimates come from the devices: the positioner's ``estimate_move_s(params, a, b)``
and ``estimate_touch_s(params)``, and whatever the subclass asks of the others with
:func:`device_estimate`; each takes the device's validated ``Params``.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from typing import Any, ClassVar

from pydantic import BaseModel, ConfigDict, Field

from labflow import clock as clocks
from labflow.geometry import ContactRules, Pose, check_contact
from labflow.protocols import Contact, ContactMotion, Film, Measurement
from labflow.roles import device_class

Lap = Callable[[str], None]


class ContactParams(BaseModel):
    """The contact rules every contact effector takes (DESIGN.md defaults); lengths in mm."""

    model_config = ConfigDict(extra="forbid")
    contact_mm: float = Field(4.5, gt=0, description="length of the contact segment")
    edge_clearance_mm: float = Field(0.5, ge=0)
    min_separation_mm: float = Field(0.5, ge=0)
    yaw_min_deg: float = 0.0
    yaw_max_deg: float = 44.0

    def rules(self) -> ContactRules:
        return ContactRules(self.contact_mm, self.edge_clearance_mm, self.min_separation_mm,
                            self.yaw_min_deg, self.yaw_max_deg)


class ContactEffector:
    """``factory(devices, **params)``: see the module doc for what a subclass declares."""

    name: ClassVar[str] = "effector"  # the plugin's name, for messages
    Params: ClassVar[type[ContactParams]] = ContactParams
    roles: ClassVar[Mapping[str, type]] = {"motion": ContactMotion}
    motion_role: ClassVar[str] = "motion"
    touches_down: ClassVar[bool] = True
    # A fault while in contact lifts at once; False leaves it to make_safe, for effectors
    # whose other instruments must be safe before the head moves.
    lift_after_fault: ClassVar[bool] = True
    # A typical move between neighbouring contacts, for estimates.
    typical_move: ClassVar[tuple[Pose, Pose]] = (Pose(0, 0, 0), Pose(5.0, 0, 20.0))

    def __init__(self, devices: Mapping[str, Any], **params: Any) -> None:
        self.p: Any = self.Params(**params)
        missing = [role for role in self.roles if role not in devices]
        if missing:
            raise ValueError(f"{self.name} needs devices for roles: {', '.join(missing)}")
        self.devices = dict(devices)
        self.motion = devices[self.motion_role]
        self.rules = self.p.rules()
        self.timing: dict[str, float] = {}  # seconds per step of the last contact (modelled)

    # -- one contact --

    async def measure(self, film: Film, pose: Pose, index: int) -> Measurement:
        if self.touches_down:
            verdict = check_contact(pose, film.region, rules=self.rules)
            if not verdict:  # never touched: stored as skipped with its reason
                return Measurement(film.id, index, pose, "skipped", False, reason=verdict.reason)
        return await self.visit(film, pose, index)

    async def visit(self, film: Film, pose: Pose, index: int) -> Measurement:
        """Move, touch down, work in contact, lift: one contact at an already checked pose."""
        lap = self._stopwatch()
        if getattr(self.motion, "homed", True) is False:  # a fresh or re-plugged positioner
            await self.motion.home()
            lap("home")
        await self.motion.move_to(pose)
        lap("move")
        contact = Contact(True)
        if self.touches_down:
            contact = await self.touchdown()
            lap("touchdown")
            if not contact.ok:
                await self.motion.lift()
                lap("lift")
                reason = f"no contact: {contact.reason}" if contact.reason else "no contact"
                return Measurement(film.id, index, pose, "failed", False, reason=reason)
        try:
            readings = await self.in_contact(film, pose, contact, lap)
        except BaseException:
            if self.touches_down and self.lift_after_fault:
                await self.motion.lift()
            raise
        if self.touches_down:
            await self.motion.lift()
            lap("lift")
        self.contact_done()
        return self.result(film, index, pose, contact, readings)

    def _stopwatch(self) -> Lap:
        """``lap(step)`` records the clock time since the last lap in ``self.timing``."""
        clock = clocks.get()
        self.timing = {}
        mark = clock.now()

        def lap(step: str) -> None:
            nonlocal mark
            now = clock.now()
            self.timing[step] = now - mark
            mark = now

        return lap

    async def touchdown(self) -> Contact:
        result: Contact = await self.motion.touchdown()
        return result

    async def in_contact(self, film: Film, pose: Pose, contact: Contact, lap: Lap) -> Any:
        """The work while the contact is made; returns what :meth:`result` needs. A subclass
        makes its own instruments safe here before it returns (the head lifts next)."""
        raise NotImplementedError

    def result(self, film: Film, index: int, pose: Pose, contact: Contact,
               readings: Any) -> Measurement:
        """The measurement from what :meth:`in_contact` returned (after the lift)."""
        raise NotImplementedError

    def contact_done(self) -> None:
        """Called after each completed contact, once ``self.timing`` holds all its steps."""

    # -- estimates for dry runs --

    @classmethod
    def estimate_contact_s(cls, graph: Any) -> float | None:
        """Modelled seconds per contact: a typical move, the touchdown and lift, and the work
        in contact; None when a device cannot tell its part."""
        p = cls.Params.model_validate(graph.recipe.effector.params)
        parts = [device_estimate(graph, cls.motion_role, "estimate_move_s", *cls.typical_move)]
        if cls.touches_down:
            parts.append(device_estimate(graph, cls.motion_role, "estimate_touch_s"))
        parts.append(cls.estimate_in_contact_s(graph, p))
        known = [x for x in parts if x is not None]
        return float(sum(known)) if len(known) == len(parts) else None

    @classmethod
    def estimate_in_contact_s(cls, graph: Any, params: Any) -> float | None:
        """Modelled seconds of the work in contact (see :func:`device_estimate`)."""
        return 0.0


def device_estimate(graph: Any, role: str, method: str, *args: Any) -> float | None:
    """What the device bound to the effector's ``role`` says an action takes, in seconds.

    Calls the device class's ``method(params, *args)`` with its validated recipe params;
    None when no device is bound there or its class gives no such estimate.
    """
    recipe = graph.recipe
    name = recipe.effector.devices.get(role) if recipe.effector else None
    spec = recipe.devices.get(name) if name else None
    if spec is None:
        return None
    factory = graph.registry.get("device", spec.plugin)
    estimate = getattr(device_class(factory), method, None)
    if estimate is None:
        return None
    model = getattr(factory, "Params", None)
    params: Any = dict(spec.params)
    if isinstance(model, type) and issubclass(model, BaseModel):
        params = model.model_validate(params)
    return float(estimate(params, *args))
