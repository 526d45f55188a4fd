"""Shared, session-wide simulator objects: generating and rendering cost about a second each."""

from __future__ import annotations

import numpy as np
import pytest

from labflow_sim.render import SimCamera
from labflow_sim.slide import Slide


@pytest.fixture(scope="session")
def slide() -> Slide:
    return Slide.generate(seed=0)


@pytest.fixture(scope="session")
def slides(slide: Slide) -> list[Slide]:
    """Four slides, for statistics over seeds."""
    return [slide] + [Slide.generate(seed=s) for s in (1, 2, 3)]


@pytest.fixture(scope="session")
def camera(slide: Slide) -> SimCamera:
    return SimCamera(slide)


@pytest.fixture(scope="session")
def labels(camera: SimCamera) -> np.ndarray:
    return camera.label_image()


@pytest.fixture(scope="session")
def clean_frame(camera: SimCamera) -> np.ndarray:
    return camera.frame(noise=False)


# --- the wire-level simulators ----------------------------------------------------------------

SMALL_SLIDE = {"slide": {"rows": 2, "cols": 3}}  # six films: quick to draw


@pytest.fixture
def run_lab():
    """``run_lab(body, **sections)``: ``await body(lab)`` with a small lab open, in fast
    simulated time; returns what ``body`` returns."""
    from labflow.clock import SimClock
    from labflow_sim.config import SimConfig
    from labflow_sim.lab import SimLab

    def run(body, scale: float = 1e5, **sections):
        config = SimConfig.model_validate({**SMALL_SLIDE, **sections})

        async def main():
            async with SimLab(config, truth_maps=False) as lab:
                return await body(lab)

        return SimClock(scale).run(main)

    return run


class LineHost:
    """The test's side of a simulated serial device, over pyserial-asyncio.

    ``send`` returns once the device has the lines: the kernel's pty hand-over is usually
    immediate but can lag by milliseconds on a loaded host, and a timing test must not let
    simulated time run on while its command is still in the kernel.
    """

    baudrate = 115200

    def __init__(self, lab, name: str, reader, writer) -> None:
        self.port = lab.ports[name]
        self.reader, self.writer = reader, writer

    @classmethod
    async def connect(cls, lab, name: str):
        import serial_asyncio

        streams = await serial_asyncio.open_serial_connection(url=lab.addresses[name],
                                                              baudrate=cls.baudrate)
        return cls(lab, name, *streams)

    async def send(self, *lines: str) -> None:
        import asyncio
        import time

        expected = self.port.received + len(lines)
        self.writer.write("".join(line + "\n" for line in lines).encode())
        give_up = time.monotonic() + 2.0
        while self.port.received < expected and time.monotonic() < give_up:
            await asyncio.sleep(0)  # no timer: simulated time stands still meanwhile

    async def readline(self, timeout: float = 120.0) -> str:
        from labflow import clock

        async with clock.get().timeout(timeout):
            return (await self.reader.readline()).decode().strip()

    async def ask(self, line: str) -> str:
        await self.send(line)
        return await self.readline()

    def close(self) -> None:
        self.writer.close()


class GcodeHost(LineHost):
    """Numbered, checksummed G-code lines, answered up to ``ok``."""

    baudrate = 250000

    def __init__(self, *args) -> None:
        super().__init__(*args)
        self.n = 0

    @classmethod
    async def connect(cls, lab, name: str = "marlin"):
        return await super().connect(lab, name)

    def numbered(self, command: str) -> str:
        from labflow_sim.marlin import numbered

        self.n += 1
        return numbered(self.n, command)

    async def until_ok(self) -> list[str]:
        lines = []
        while not lines or lines[-1] != "ok":
            lines.append(await self.readline())
        return lines

    async def cmd(self, command: str) -> list[str]:
        """Send one numbered command; every line up to and including its ``ok``."""
        await self.send(self.numbered(command))
        return await self.until_ok()


@pytest.fixture
def gcode():
    return GcodeHost


@pytest.fixture
def line_host():
    return LineHost


def open_visa(resource: str, timeout_ms: int = 5000):
    """A pyvisa-py SOCKET session (blocking: call it from a thread)."""
    import pyvisa

    rm = pyvisa.ResourceManager("@py")
    return rm.open_resource(resource, read_termination="\n", write_termination="\n",
                            timeout=timeout_ms)


@pytest.fixture
def visa():
    return open_visa


def place_probe(lab, xy=None, yaw: float = 15.0, press_mm: float | None = 0.05):
    """Put the head by hand with its contact point at ``xy`` (default: the centre of the last
    film, the most conductive), its tips pressed ``press_mm`` past the lowest tip's surface
    (negative: hovering), or lifted 5 mm when None. Returns the outer tips (a, b)."""
    import numpy as np

    from labflow.geometry import Pose

    x, y = lab.slide.films[-1].center if xy is None else xy
    command = lab.head.arm.command_for(Pose(float(x), float(y), yaw))
    tips = lab.head.tip_positions(command)
    surface = lab.gantry.surface_at(tips)
    z = surface.min() - press_mm if press_mm is not None else surface.max() + 5.0
    lab.gantry.place(np.array([command.x, command.y, z, yaw]))
    return tips[0], tips[-1]


@pytest.fixture
def place():
    return place_probe
