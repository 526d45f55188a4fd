"""The four-point effector's contact sequence, with the real Keithley driver on a scripted peer.

Motion and light here are small recorders (they are not what is tested); the source meter is
the real driver talking SCPI to a scripted photoconductor whose current depends on whether
the recorder light is on. One shared log shows the order across all three devices.
"""

from __future__ import annotations

import asyncio

import numpy as np
import pytest

from labflow.geometry import PolygonRegion, Pose
from labflow.protocols import Contact, Film
from labflow_fourpoint.effector import FourPointProbe
from labflow_keithley.driver import Keithley2400

G_DARK, G_PH = 1e-9, 5e-8


class Photoconductor:
    def __init__(self, log: list[str], light: Recorder) -> None:
        self.log, self.light = log, light
        self.level, self.sweep, self.mode, self.output = 0.0, {}, "FIX", False
        self.count = 1  # :TRIG:COUN, readings per :READ? at a fixed level

    def __call__(self, message: str) -> str | None:
        answers = [a for a in map(self.command, message.split(";")) if a is not None]
        return ";".join(answers) if answers else None

    def command(self, line: str) -> str | None:
        head, _, arg = line.partition(" ")
        if head == "*IDN?":
            return "KEITHLEY INSTRUMENTS INC.,MODEL 2400,1,C30"
        if head == ":SYST:LFR?":
            return "50"
        if head == ":SYST:ERR?":
            return '0,"No error"'
        if head == ":OUTP?":
            return "1" if self.output else "0"
        if head == ":SOUR:VOLT":
            self.level = float(arg)
        elif head == ":SOUR:VOLT:MODE":
            self.mode = arg
        elif head == ":TRIG:COUN":
            self.count = int(arg)
        elif head in (":SOUR:VOLT:STAR", ":SOUR:VOLT:STOP", ":SOUR:SWE:POIN"):
            self.sweep[head] = float(arg)
        elif head == ":OUTP":
            self.output = arg == "ON"
            self.log.append(f"meter output {arg}")
        elif head in (":READ?", ":INIT"):
            self.log.append("meter read lit" if self.light.lit else "meter read dark")
            n = int(self.sweep[":SOUR:SWE:POIN"]) if self.mode == "SWE" else 1
            if self.mode == "SWE":
                vs = np.linspace(self.sweep[":SOUR:VOLT:STAR"], self.sweep[":SOUR:VOLT:STOP"], n)
            else:
                vs = np.full(self.count, self.level)
            g = G_DARK + (G_PH if self.light.lit else 0.0)
            readings = ",".join(f"{v:.6e},{g * v:.6e},0" for v in vs)
            if head == ":READ?":
                return readings
            self.trace = readings  # :INIT keeps them in the buffer, for :TRAC:DATA?
        elif head == "*OPC?":
            return "1"
        elif head == ":TRAC:DATA?":
            self.log.append("meter fetch")
            return self.trace
        return None


class Recorder:
    """A light and a positioner that log what they were asked to do."""

    def __init__(self, log: list[str]) -> None:
        self.log = log
        self.lit = False

    async def set_many(self, levels: dict[int, float]) -> None:
        self.lit = True
        self.log.append(f"light on {sorted(levels)}")

    async def set_all(self, level: float) -> None:
        self.lit = True
        self.log.append("light on all")

    async def set(self, channel: int, level: float) -> None:
        await self.set_many({channel: level})

    async def off(self) -> None:
        self.lit = False
        self.log.append("light off")

    async def move_to(self, pose: Pose) -> None:
        self.log.append(f"move {pose.x:g},{pose.y:g}")

    async def touchdown(self) -> Contact:
        self.log.append("touchdown")
        return Contact(True, z_mm=1.02)

    async def lift(self) -> None:
        self.log.append("lift")

    async def position(self) -> Pose:
        return Pose(0, 0, 0)

    async def stop(self) -> None:
        self.log.append("stop")


FILM = Film("F1", PolygonRegion(np.array([[0, 0], [10, 0], [10, 8], [0, 8]], float)), (5, 4))


def probe_with(peer_factory, mode: str):
    log: list[str] = []
    rec = Recorder(log)
    peer = peer_factory(Photoconductor(log, rec))
    meter = Keithley2400(peer.resource, mode=mode)
    probe = FourPointProbe({"motion": rec, "meter": meter, "light": rec})
    return probe, meter, log


@pytest.mark.parametrize("mode", ["buffered", "point"])
def test_one_contact_in_order_and_g_ph(scripted_socket, mode):
    probe, meter, log = probe_with(scripted_socket, mode)

    async def go():
        async with meter:
            return await probe.measure(FILM, Pose(5, 4, 10), 0)

    m = asyncio.run(go())
    assert m.status == "measured" and m.valid, m.reason
    assert m.fields["g_ph_S"] == pytest.approx(G_PH, rel=1e-4)
    assert m.fields["g_dark_S"] == pytest.approx(G_DARK, rel=1e-3)
    assert len(m.arrays["voltage"]) == 40 and m.arrays["voltage"][0] == -40
    events = [e for i, e in enumerate(log) if i == 0 or e != log[i - 1]]  # points repeat
    # Buffered, the readings come back after the sweep: the dark ones while the LEDs go on,
    # the lit ones while the probe lifts, once the LEDs are off and the source is safe. Each
    # pair runs at once on two devices, so either may log first.
    fetch = {"meter fetch"} if mode == "buffered" else set()
    contact = events[: events.index("lift") + 1 + len(fetch)]
    lit = contact.index("meter read lit")
    assert contact[:lit - 1 - len(fetch)] == [
        "move 5,4",
        "touchdown",
        "meter output ON",
        "meter read dark",  # the contact check's burst at the bias, then the dark sweep
    ]
    assert set(contact[lit - 1 - len(fetch):lit]) == {"light on all"} | fetch
    assert contact[lit:lit + 3] == ["meter read lit", "meter output OFF", "light off"]
    assert set(contact[lit + 3:]) == {"lift"} | fetch


def test_an_off_film_pose_is_skipped_untouched(scripted_socket):
    probe, meter, log = probe_with(scripted_socket, "buffered")

    async def go():
        async with meter:
            return await probe.measure(FILM, Pose(9.5, 4, 0), 3)

    m = asyncio.run(go())
    assert m.status == "skipped" and not m.valid
    assert "leaves the film" in m.reason
    assert not [e for e in log if e.startswith(("move", "touchdown", "meter read"))]
    assert "g_ph_S" not in m.fields


def test_make_safe_order_source_then_light_then_lift(scripted_socket):
    probe, meter, log = probe_with(scripted_socket, "point")

    async def go():
        async with meter:
            task = asyncio.create_task(probe.measure(FILM, Pose(5, 4, 10), 0))
            while "light on all" not in log:
                await asyncio.sleep(0.002)
            task.cancel()
            with pytest.raises(asyncio.CancelledError):
                await task
            mark = len(log)
            await probe.make_safe()
            return log[mark:]

    after = asyncio.run(go())
    # The cancelled contact made itself safe first (source off, then light off) ...
    cut = log.index("light on all")
    tail = [e for e in log[cut:] if not e.startswith("meter read")]
    assert tail[:3] == ["light on all", "meter output OFF", "light off"]
    # ... and the engine's make_safe runs the same order, ending with the lift.
    assert after == ["meter output OFF", "light off", "lift"]


def test_after_the_lit_sweep_the_probe_moves_on_to_the_next_planned_pose(scripted_socket):
    """Handed the slide's plan, a contact ends on the way to the next pose: lifted and moved
    while its lit readings come back. The last pose has no next; a move that fails is left to
    the next contact, and the measurement stands."""
    probe, meter, log = probe_with(scripted_socket, "buffered")
    plan = [Pose(5, 4, 10), Pose(6, 4, 10)]

    async def go():
        async with meter:
            await probe.prepare_plan(plan)
            first = await probe.measure(FILM, plan[0], 0)
            mark = len(log)
            last = await probe.measure(FILM, plan[1], 1)
            return first, mark, last

    first, mark, last = asyncio.run(go())
    assert first.valid and last.valid
    contact, second = log[:mark], log[mark:]
    assert contact[-1] == "lift" and "move 6,4" in contact  # the next pose, inside contact 1
    assert contact.index("move 6,4") > contact.index("meter output OFF")  # made safe first
    assert not [e for e in second[second.index("touchdown"):] if e.startswith("move")]


def test_a_failed_move_on_leaves_the_contact_measured(scripted_socket):
    probe, meter, log = probe_with(scripted_socket, "buffered")
    moves = probe.motion.move_to

    async def refuse_the_next(pose):
        if pose.x == 6:
            raise RuntimeError("envelope")
        await moves(pose)

    probe.motion.move_to = refuse_the_next

    async def go():
        async with meter:
            await probe.prepare_plan([Pose(5, 4, 10), Pose(6, 4, 10)])
            return await probe.measure(FILM, Pose(5, 4, 10), 0)

    assert asyncio.run(go()).valid


class Board(Recorder):
    """A light that waits its settle and decay apart, as the LED board does (logged)."""

    async def set_all(self, level: float, settle: bool = True) -> None:
        await super().set_all(level)
        self.log.append(f"light on all, settle {'in it' if settle else 'apart'}")

    async def wait_lit(self, early_s: float = 0.0) -> float:
        self.log.append(f"wait lit, {early_s:g} s early")
        return 0.0

    async def wait_dark(self, early_s: float = 0.0) -> float:
        self.log.append(f"wait dark, {early_s:g} s early")
        return 0.0


def test_the_check_comes_before_the_decay_and_queries_go_out_a_round_trip_early(
        scripted_socket):
    """The contact check runs while the last contact's LED decay runs on; the dark sweep
    waits what is left of it, the lit sweep the LEDs' settle, each query sent
    ``query_lead_s`` before its wait ends (the contact settle's too: 0.27 of its 0.3 s)."""
    log: list[str] = []
    board = Board(log)
    meter = Keithley2400(scripted_socket(Photoconductor(log, board)).resource, mode="buffered")
    probe = FourPointProbe({"motion": board, "meter": meter, "light": board})

    async def go():
        async with meter:
            return await probe.measure(FILM, Pose(5, 4, 10), 0)

    assert asyncio.run(go()).status == "measured"
    steps = [e for e in log if not e.startswith("meter output")]
    start = steps.index("touchdown")
    assert steps[start:start + 4] == ["touchdown", "meter read dark", "wait dark, 0.03 s early",
                                      "meter read dark"]
    lit = steps.index("meter read lit")
    assert steps[lit - 1] == "wait lit, 0.03 s early"
    assert "light on all, settle apart" in steps[start:lit]
    # The settle is waited whole but for the check's lead (which is booked to it).
    assert probe.timing["contact_settle"] >= 0.27
