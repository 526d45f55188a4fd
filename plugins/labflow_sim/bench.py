"""``labflow bench sim``: what the simulator's queries and renders cost."""

from __future__ import annotations

import argparse
import time
from collections.abc import Callable


def _per_call(fn: Callable[[], object], calls: int) -> float:
    """Seconds per call, the best of three batches (shared machines are noisy)."""
    best = float("inf")
    for _ in range(3):
        t0 = time.perf_counter()
        for _ in range(calls):
            fn()
        best = min(best, (time.perf_counter() - t0) / calls)
    return best


class SimBenchmark:
    help = "time the slide model's queries and the camera's renders"

    def configure(self, parser: argparse.ArgumentParser) -> None:
        parser.add_argument("--seed", type=int, default=0)
        parser.add_argument("--calls", type=int, default=500, help="calls per timed query")

    def run(self, args: argparse.Namespace) -> int:
        import numpy as np

        from labflow.errors import UsageError
        from labflow.tables import format_table
        from labflow_sim.render import SimCamera
        from labflow_sim.slide import Slide

        if args.calls < 1:
            raise UsageError(f"--calls must be >= 1, not {args.calls}")
        n = args.calls
        t0 = time.perf_counter()
        slide = Slide.generate(seed=args.seed)
        t_gen = time.perf_counter() - t0
        rng = np.random.default_rng(1)
        film = slide.films[len(slide.films) // 2]
        a, b = film.center - [2.25, 0.0], film.center + [2.25, 0.0]
        # 1000 random probe lines over the slide, 4.5 mm long, any yaw in [0, 44] deg.
        mids = film.center + rng.uniform(-30, 30, (1000, 2))
        yaw = np.radians(rng.uniform(0, 44, 1000))
        half = 2.25 * np.column_stack([np.cos(yaw), np.sin(yaw)])
        pa, pb = mids - half, mids + half
        pts = rng.uniform([20, 15], [100, 75], (1000, 2))

        rows = [
            ("generate slide (35 films)", 1, t_gen * 1e3, "ms"),
            ("conductance_along, one line", n, _per_call(lambda: slide._conductance(a, b),
                                                         n) * 1e6, "us"),
            ("conductance_along, the same line again", n,
             _per_call(lambda: slide.conductance_along(a, b), n) * 1e6, "us"),
            ("conductance_along, 1000 lines / line", 3,
             _per_call(lambda: slide.conductance_along(pa, pb), 3) * 1e6 / 1000, "us"),
            ("surface_z, one point", n, _per_call(lambda: slide.surface_z(60.0, 45.0), n) * 1e6,
             "us"),
            ("surface_z, 1000 points / point", 3,
             _per_call(lambda: slide.surface_z(pts[:, 0], pts[:, 1]), 3) * 1e6 / 1000, "us"),
            ("thickness_along, 100 samples", n,
             _per_call(lambda: slide.thickness_along(a, b, 100), n) * 1e6, "us"),
        ]
        t0 = time.perf_counter()
        camera = SimCamera(slide)
        camera.frame()
        t_first = time.perf_counter() - t0
        t_next = _per_call(lambda: camera.frame(seed=2), 1)
        t_labels = _per_call(camera.label_image, 1)
        rows += [
            ("first frame (rays, appearance, render)", 1, t_first * 1e3, "ms"),
            ("next frame (1400 x 900)", 3, t_next * 1e3, "ms"),
            ("label image (truth in the frame)", 3, t_labels * 1e3, "ms"),
        ]
        print(format_table(("operation", "calls", "time", "unit"), rows))
        return 0


class WireBenchmark:
    help = "time the wire simulators: round trips, a 40-point sweep, whole simulated contacts"

    def configure(self, parser: argparse.ArgumentParser) -> None:
        parser.add_argument("--seed", type=int, default=0)
        parser.add_argument("--contacts", type=int, default=5, help="simulated contacts")
        parser.add_argument("--calls", type=int, default=200, help="round trips per timing")

    def run(self, args: argparse.Namespace) -> int:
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
