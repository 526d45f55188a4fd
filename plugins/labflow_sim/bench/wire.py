"""``labflow bench sim-wire``: what the wire simulators' round trips and whole contacts cost."""

from __future__ import annotations

import argparse
import time


def run(args: argparse.Namespace) -> int:
    """``labflow bench sim-wire``: print the table."""
    import math

    from labflow.clock import SimClock
    from labflow.errors import UsageError
    from labflow.tables import format_table

    if args.contacts < 1 or args.calls < 1:
        raise UsageError("--contacts and --calls must be >= 1")
    rows = SimClock(math.inf).run(lambda: _wire_rows(args.seed, args.contacts, args.calls))
    print(format_table(("operation", "calls", "wall", "unit", "simulated s"), rows))
    return 0


async def _wire_rows(seed: int, contacts: int, calls: int) -> list[tuple]:
    """Round trips through each transport, then whole contacts: move, touch down, dark and lit
    40-point sweeps, lift; wall time against the simulated time they stand for."""
    import asyncio

    import pyvisa
    import serial_asyncio

    from labflow.geometry import Pose
    from labflow_sim.config import SimConfig
    from labflow_sim.lab import SimLab
    from labflow_sim.marlin import numbered

    loop = asyncio.get_running_loop()
    async with SimLab(SimConfig.model_validate({"slide": {"seed": seed}}),
                      truth_maps=False) as lab:
        marlin = await serial_asyncio.open_serial_connection(url=lab.addresses["marlin"],
                                                             baudrate=250000)
        leds = await serial_asyncio.open_serial_connection(url=lab.addresses["leds"],
                                                           baudrate=115200)
        smu = await asyncio.to_thread(
            pyvisa.ResourceManager("@py").open_resource, lab.addresses["keithley"],
            read_termination="\n", write_termination="\n", timeout=10000)
        n = 0

        async def gcode(command: str) -> None:
            nonlocal n
            n += 1
            marlin[1].write((numbered(n, command) + "\n").encode())
            while (await marlin[0].readline()).strip() != b"ok":
                pass

        async def led(command: str) -> None:
            leds[1].write((command + "\n").encode())
            await leds[0].readline()

        def timed(calls_: int, sim0: float, t0: float, label: str) -> tuple:
            wall = (time.perf_counter() - t0) / calls_
            unit = "ms" if wall > 1e-3 else "us"
            return (label, calls_, wall * (1e3 if unit == "ms" else 1e6), unit,
                    round((loop.time() - sim0) / calls_, 4))

        rows = []
        await gcode("G28")
        sim0, t0 = loop.time(), time.perf_counter()
        for _ in range(calls):
            await gcode("M114")
        rows.append(timed(calls, sim0, t0, "G-code round trip (M114, pty)"))
        sim0, t0 = loop.time(), time.perf_counter()
        await asyncio.to_thread(lambda: [smu.query("*IDN?") for _ in range(calls)])
        rows.append(timed(calls, sim0, t0, "SCPI round trip (*IDN?, pyvisa TCP)"))
        sweep = (":SOUR:FUNC VOLT;:SENS:CURR:PROT 1e-3;:SOUR:VOLT:MODE SWE;:SOUR:VOLT:STAR -40;"
                 "STOP 40;:SOUR:SWE:POIN 40;:TRIG:COUN 40;:FORM:ELEM VOLT,CURR;:OUTP ON")
        await asyncio.to_thread(smu.write, sweep)
        sim0, t0 = loop.time(), time.perf_counter()
        for _ in range(10):
            await asyncio.to_thread(smu.query, ":READ?")
        rows.append(timed(10, sim0, t0, "40-point :READ? sweep"))

        sim0, t0 = loop.time(), time.perf_counter()
        films = lab.slide.films
        for k in range(contacts):
            film = films[k % len(films)]
            command = lab.head.arm.command_for(Pose(*film.center, 20.0))
            surface = lab.gantry.surface_at(lab.head.tip_positions(command))
            await gcode(f"G1 X{command.x:.4f} Y{command.y:.4f} A20 Z{surface.max() + 1:.4f} "
                        "F6000")
            await gcode(f"G1 Z{surface.min() - 0.05:.4f} F120")
            await gcode("M400")
            await asyncio.to_thread(smu.query, ":READ?")
            await led("ON ALL")
            await asyncio.sleep(5 * lab.config.leds.tau_s)
            await asyncio.to_thread(smu.query, ":READ?")
            await led("OFF ALL")
            await gcode(f"G1 Z{surface.max() + 1:.4f} F600")
            await gcode("M400")
        rows.append(timed(contacts, sim0, t0, "whole contact (move, touch, 2 sweeps, lift)"))
        await asyncio.to_thread(smu.close)
        marlin[1].close()
        leds[1].close()
    return rows
