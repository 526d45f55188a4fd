"""The SourceMeter's transport: SCPI messages over TCP on 127.0.0.1, one session per client.

Every message costs ``message_s`` (parsing); one holding a query costs ``round_trip_s``
instead (the host's write, the bus turnaround and the answer back); an answer carrying more
than one reading adds ``reading_transfer_s`` per reading. A ``timeout`` fault loses a
message holding a query, unanswered.
"""

from __future__ import annotations

import asyncio
from collections.abc import Callable
from typing import Any

from labflow import clock
from labflow_sim.faults import FaultPlan
from labflow_sim.ivlaw import IvLaw
from labflow_sim.keithley.commands import Instrument
from labflow_sim.keithley.physics import KeithleyConfig, ReadingModel
from labflow_sim.scpi import ScpiError, parse_commands


class KeithleySim:
    """The instrument on the wire: SCPI in, readings out, on the lab's clock."""

    def __init__(self, config: KeithleyConfig, sample: Callable[[float], float],
                 plan: FaultPlan, log: Any, seed: int, iv: IvLaw | None = None) -> None:
        self.config = config
        self.plan = plan
        self.instrument = Instrument(ReadingModel(config, sample, seed, iv), plan, log)
        self._server: asyncio.AbstractServer | None = None
        self._lock = asyncio.Lock()
        self._conns: set[asyncio.StreamWriter] = set()

    @property
    def resource(self) -> str:
        assert self._server is not None
        port = self._server.sockets[0].getsockname()[1]
        return f"TCPIP::127.0.0.1::{port}::SOCKET"

    @property
    def output_level(self) -> float:
        """What the terminals carry now: the sweep point being read, the level, or 0 (off)."""
        return self.instrument.output_level

    async def start(self) -> None:
        self.instrument.reset_time()
        self._server = await asyncio.start_server(self._client, "127.0.0.1", self.config.port)

    async def stop(self) -> None:
        if self._server is not None:
            self._server.close()
            for writer in list(self._conns):
                writer.close()
            await self._server.wait_closed()
            self._server = None

    async def _client(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        self._conns.add(writer)
        try:
            while True:
                try:
                    raw = await reader.readuntil(b"\n")
                except asyncio.LimitOverrunError as exc:
                    await reader.readexactly(exc.consumed)
                    self.instrument.errors.push(-363)
                    continue
                except (asyncio.IncompleteReadError, ConnectionError):
                    return
                # busy(): a client in a thread (pyvisa) is waiting on this request.
                with clock.get().busy():
                    async with self._lock:
                        answer = await self.handle(raw.decode("latin-1").strip())
                    if answer is not None:
                        writer.write(answer.encode("latin-1") + b"\n")
                        await writer.drain()
        finally:
            self._conns.discard(writer)
            writer.close()

    async def handle(self, message: str) -> str | None:
        """Run one message; the joined answers of its queries, or None if it has none."""
        if not message:
            return None
        self.plan.count("keithley")
        await asyncio.sleep(self.config.message_s)
        try:
            commands = parse_commands(message)
        except ScpiError as exc:
            self.instrument.errors.push(exc.code)
            return None
        if any(c.query for c in commands):
            await asyncio.sleep(max(0.0, self.config.round_trip_s - self.config.message_s))
            fault = self.plan.take("keithley", "timeout")
            if fault is not None:
                self.plan.record(fault, message=message)
                return None  # lost: the host's read will time out
        answers, readings = await self.instrument.execute(commands)
        if readings > 1:  # a buffered sweep's data coming back over the bus
            await asyncio.sleep(readings * self.config.reading_transfer_s)
        return ";".join(answers) if answers else None
