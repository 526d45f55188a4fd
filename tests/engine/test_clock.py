"""Simulated time: only modelled device time counts, across ptys, sockets and threads."""

from __future__ import annotations

import asyncio
import os
import pty
import socket
import time
import tty

import pytest

from labflow import clock as clocks
from labflow.clock import RealClock, SimClock


def burn(seconds: float) -> None:
    end = time.perf_counter() + seconds
    while time.perf_counter() < end:
        pass


async def workload() -> float:
    clock = clocks.get()

    async def device(n: int, dt: float) -> None:
        for _ in range(n):
            await clock.sleep(dt)
            burn(0.002)  # host processing between modelled steps

    await asyncio.gather(device(20, 0.5), device(10, 1.2), device(4, 2.0))
    return clock.now()


def test_host_processing_does_not_count_and_scale_does_not_matter():
    results = [SimClock(scale).run(workload) for scale in (50.0, 5000.0, float("inf"))]
    # The longest device models 12 s; 34 bursts of 2 ms of host work add nothing.
    assert results == [pytest.approx(12.0, abs=1e-9)] * 3


def test_a_simulated_run_is_faster_than_real_time_by_its_scale():
    start = time.monotonic()
    assert SimClock(20.0).run(workload) == pytest.approx(12.0)
    wall = time.monotonic() - start
    assert 12.0 / 20 * 0.9 < wall < 12.0 / 20 + 1.5


def test_a_deadline_fires_in_virtual_time_when_nothing_answers():
    async def main():
        clock = clocks.get()
        start_wall = time.monotonic()
        with pytest.raises(TimeoutError):
            async with clock.timeout(30.0):
                await asyncio.Event().wait()
        return clock.now(), time.monotonic() - start_wall

    virtual, wall = SimClock(1000.0, stall_s=0.2).run(main)
    assert virtual == pytest.approx(30.0)
    assert wall >= 0.2  # a deadline is reached only after a real stall


def test_a_deadline_is_not_a_jump_target_while_a_device_is_busy():
    """A reply that comes after modelled work beats a later deadline, every time."""

    async def main():
        clock = clocks.get()
        for _ in range(20):
            async with clock.timeout(5.0):
                await clock.sleep(4.9)
        return clock.now()

    assert SimClock(1e6).run(main) == pytest.approx(98.0)


def _pty_pair() -> tuple[int, int]:
    master, slave = pty.openpty()
    tty.setraw(master)
    tty.setraw(slave)
    return master, slave


def test_pty_round_trips_with_modelled_latency_are_exact():
    """A responder on a pty master answers after 0.25 s of modelled time; the client waits
    on the slave under a deadline. No deadline may fire, and virtual time must be exact."""

    async def main():
        loop = asyncio.get_running_loop()
        clock = clocks.get()
        master, slave = _pty_pair()
        replies: asyncio.Queue[bytes] = asyncio.Queue()

        async def answer(data: bytes) -> None:
            await clock.sleep(0.25)
            os.write(master, b"ok " + data)

        loop.add_reader(master, lambda: loop.create_task(answer(os.read(master, 64))))
        loop.add_reader(slave, lambda: replies.put_nowait(os.read(slave, 64)))
        try:
            for i in range(40):
                os.write(slave, f"{i}".encode())
                async with clock.timeout(1.0):
                    reply = await replies.get()
                assert reply.startswith(b"ok")
            return clock.now()
        finally:
            loop.remove_reader(master)
            loop.remove_reader(slave)
            os.close(master)
            os.close(slave)

    assert SimClock(1e6).run(main) == pytest.approx(10.0)


def test_blocking_client_in_a_thread_against_an_in_loop_server():
    """The pyvisa pattern: a blocking socket in an executor thread, the instrument simulator
    on the loop modelling 0.1 s per reading, while another device keeps its own timers (so a
    premature jump of the clock, while a reply is in flight, would show as extra time)."""

    async def main():
        clock = clocks.get()

        async def serve(reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
            while line := await reader.readline():
                with clock.busy():  # as every simulator serving a request does
                    await clock.sleep(0.1)
                    writer.write(b"1.0e-6\n" if line.strip() == b"READ?" else b"?\n")
                    await writer.drain()
            writer.close()

        server = await asyncio.start_server(serve, "127.0.0.1", 0)
        port = server.sockets[0].getsockname()[1]
        sock = socket.create_connection(("127.0.0.1", port))
        sock.settimeout(10)
        stream = sock.makefile("rwb")

        def query() -> bytes:
            stream.write(b"READ?\n")
            stream.flush()
            return stream.readline()

        async def other_device() -> None:
            while True:
                await clock.sleep(0.37)

        ticker = asyncio.create_task(other_device())
        for _ in range(30):
            assert await asyncio.to_thread(query) == b"1.0e-6\n"
        ticker.cancel()
        stream.close()
        sock.close()
        server.close()
        return clock.now()

    assert SimClock(1e6).run(main) == pytest.approx(3.0, rel=1e-6)


def test_work_in_a_thread_takes_no_virtual_time():
    """Host computation handed to a thread (e.g. inference) must not let devices run on."""

    async def main():
        clock = clocks.get()
        ticks = 0

        async def other_device() -> None:
            nonlocal ticks
            while True:
                await clock.sleep(0.01)
                ticks += 1

        ticker = asyncio.create_task(other_device())
        await clock.sleep(0.05)
        before = ticks, clock.now()
        await asyncio.to_thread(burn, 0.2)  # 0.2 s of host work: 2000 ticks at this scale
        after = ticks, clock.now()
        ticker.cancel()
        return before, after

    before, after = SimClock(100.0, stall_s=5.0).run(main)
    assert after[1] - before[1] < 0.03 and after[0] - before[0] <= 2


def test_real_clock_runs_in_real_time():
    async def main():
        start = time.monotonic()
        await clocks.get().sleep(0.05)
        return time.monotonic() - start

    assert RealClock().run(main) >= 0.05
    with pytest.raises(ValueError):
        clocks.make(False, 10.0)
