"""`labflow.pty.LinePty`: a simulator's serial port on the running loop, driven by a real
`SerialLine` client as a plugin's driver would be."""

from __future__ import annotations

import asyncio
import math
import os

from labflow import clock as clocks
from labflow.pty import LinePty
from labflow.serialio import SerialLine


def test_lines_in_and_answers_out_through_a_stable_link(tmp_path):
    heard: list[str] = []

    async def main() -> tuple[str, str, bool]:
        def on_line(text: str) -> None:
            heard.append(text)
            if text == "MEAS?":  # answered later, from a task, in simulated time
                async def later() -> None:
                    await clocks.get().sleep(0.5)
                    pty.write_line("R=12 T=23")
                asyncio.get_running_loop().create_task(later())
            else:
                pty.write_line("ID SIM 1.0")

        pty = LinePty(on_line, link=tmp_path / "probe")
        pty.open()
        line = SerialLine(pty.port, "probe", timeout_s=1.0, retries=0, boot_s=0)
        await line.open()
        try:
            t0 = clocks.get().now()
            idn = await line.request("ID?")
            reading = await line.request("MEAS?")
            took = clocks.get().now() - t0
        finally:
            await line.close()
            pty.close()
        return idn, reading, 0.5 <= took < 0.6

    idn, reading, timed = clocks.SimClock(math.inf).run(main)
    assert (idn, reading, timed) == ("ID SIM 1.0", "R=12 T=23", True)
    assert heard == ["ID?", "MEAS?"]
    assert not os.path.lexists(tmp_path / "probe")  # the link goes with the port
