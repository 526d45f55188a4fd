"""Driver behaviour against a small, honest peer: reconnects, re-homing, touchdown moves."""

from __future__ import annotations

import asyncio

import pytest
from marlin_peers import Peer, TinyMarlin, run_sim

from labflow import clock
from labflow.geometry import Pose
from labflow_marlin.driver import Marlin, ReconnectFailed
from labflow_marlin.link import MarlinError


@pytest.fixture
def tiny(port):
    peer = Peer(port)
    yield TinyMarlin(peer)
    peer.close()


def test_reconnect_rehomes_before_the_next_move(tiny):
    async def main():
        tiny.attach()
        marlin = Marlin(port=str(tiny.peer.path), r0_mm=0.0, reconnect_delay_s=0.5)
        await marlin.open()
        await marlin.home()
        await marlin.move_to(Pose(10.0, 20.0, 0.0))
        tiny.unplug()
        await asyncio.sleep(0.2)
        assert not marlin.homed  # the driver saw the port go and forgot where it is
        asyncio.get_running_loop().call_later(1.2, tiny.replug)
        before = len(tiny.commands)
        await marlin.move_to(Pose(30.0, 40.0, 0.0))
        after = [c.split(" F")[0] for c in tiny.commands[before:]]
        assert after == ["M115", "G28", "M114", "G1 X30 Y40 A0", "M400", "M114"]  # Z is up
        assert marlin.reconnects == 1 and marlin.homes == 2
        assert tiny.pos["X"] == 30.0 and tiny.pos["Y"] == 40.0
        await marlin.close()

    run_sim(main)


def test_reconnect_gives_up_after_bounded_retries(tiny):
    async def main():
        tiny.attach()
        marlin = Marlin(port=str(tiny.peer.path), reconnect_attempts=3, reconnect_delay_s=0.5)
        await marlin.open()
        await marlin.home()
        tiny.unplug()  # and it never comes back
        await asyncio.sleep(0.1)
        start = clock.get().now()
        with pytest.raises(ReconnectFailed, match=r"could not reconnect \(4 tries\)"):
            await marlin.move_to(Pose(10.0, 10.0, 0.0))
        assert clock.get().now() - start == pytest.approx(0.5 + 1.0 + 2.0 + 4.0)
        await marlin.close()

    run_sim(main)


def test_refused_moves_are_errors(tiny):
    async def main():
        tiny.attach()
        marlin = Marlin(port=str(tiny.peer.path), r0_mm=0.0)
        await marlin.open()
        await marlin.home()
        tiny.execute = lambda body: ["echo:Home XYZA First"] if body.startswith("G1") else []
        with pytest.raises(MarlinError, match="Home XYZA First"):
            await marlin.move_to(Pose(10.0, 10.0, 0.0))
        assert not marlin.homed
        await marlin.close()

    run_sim(main)


def test_touchdown_moves_z_alone_fast_then_slow(tiny):
    async def main():
        tiny.attach()
        marlin = Marlin(port=str(tiny.peer.path), r0_mm=0.0, surface_z_mm=1.0)
        await marlin.open()
        await marlin.home()
        with pytest.raises(MarlinError, match="needs a completed move"):
            await marlin.touchdown()
        await marlin.move_to(Pose(40.0, 30.0, 10.0))
        before = len(tiny.commands)
        contact = await marlin.touchdown()
        assert contact.ok and contact.z_mm == pytest.approx(0.95)
        # Fast to 0.3 mm above the surface, then slowly to 0.05 mm past it.
        assert tiny.commands[before:] == ["G1 Z1.3 F600", "M400", "G1 Z0.95 F60", "M400"]
        before = len(tiny.commands)
        await marlin.lift()  # a lift is confirmed
        assert tiny.commands[before:] == ["G1 Z3 F600", "M400", "M114"]
        assert tiny.pos["Z"] == 3.0
        await marlin.close()

    run_sim(main)


def test_a_move_to_where_the_carriage_stands_sends_nothing(tiny):
    """With backlash compensation, a second move to the same pose used to reverse each axis
    by the backlash (a move that goes nowhere, and takes time); it sends nothing now, and a
    move elsewhere still approaches as the model says."""
    from labflow.kinematics import ArmModel

    async def main():
        tiny.attach()
        marlin = Marlin(port=str(tiny.peer.path), r0_mm=0.0)
        await marlin.open()
        await marlin.home()
        marlin.set_kinematics(ArmModel(0.0, backlash_x_mm=0.05, backlash_y_mm=0.04))
        for pose in (Pose(40.0, 30.0, 0.0), Pose(20.0, 10.0, 0.0)):  # from + and from -
            await marlin.move_to(pose)
            before = len(tiny.commands)
            await marlin.move_to(pose)
            assert tiny.commands[before:] == []
            assert await marlin.position() == pytest.approx(pose)
        await marlin.move_to(Pose(20.0, 12.0, 0.0))  # X stays: Y goes + to 12, no lag
        assert tiny.commands[-3].split(" F")[0] == "G1 X19.95 Y12 A0"
        await marlin.close()

    run_sim(main)


def test_registered_as_the_marlin_device_with_its_params(monkeypatch):
    from labflow.engine import instantiate
    from labflow.plugins import get_registry, reset_registry
    from labflow.protocols import Motion

    monkeypatch.setenv("LABFLOW_PLUGINS", "labflow_marlin")
    reset_registry()
    factory = get_registry().get("device", "marlin")
    assert factory is Marlin
    marlin = instantiate(factory, {"port": "/dev/ttyACM0", "envelope": {"x": [0, 100]},
                                   "yaw_axis": "E", "r0_mm": 20})
    assert isinstance(marlin, Motion)
    assert marlin.params.envelope.x == (0, 100) and marlin.arm.r0 == 20
    assert marlin.check_pose(Pose(120.0, 10.0, 0.0)).startswith("X 120.000 mm is outside")
    with pytest.raises(ValueError, match="low < high"):
        instantiate(factory, {"port": "p", "envelope": {"y": [50, 10]}})
