"""``labflow motion jog``: move the contact point from the keyboard and record positions.

Arrow keys move it in X and Y (right = +X, down = +Y, as in the camera image), Page Up/Down
raise and lower Z, ``[`` and ``]`` turn the yaw about the contact point, ``+``/``-`` change the
step, ``r`` records the position under a label, and Esc quits. Recordings go to a YAML file
(``points: [{label, x, y, z, yaw, gantry_x, gantry_y}]``, contact-point coordinates), which
is how a bench user collects camera calibration pairs and touch-off points (labels starting
with ``touch``, read by the driver's ``surface_points``).
"""

from __future__ import annotations

import asyncio
import contextlib
import os
import sys
import termios
import tty
from collections.abc import Iterator
from pathlib import Path
from typing import Any, TextIO

import yaml

from labflow.geometry import Pose
from labflow_marlin.driver import Marlin
from labflow_marlin.link import MarlinError

KEYS = {
    b"\x1b[A": "up", b"\x1bOA": "up", b"\x1b[B": "down", b"\x1bOB": "down",
    b"\x1b[C": "right", b"\x1bOC": "right", b"\x1b[D": "left", b"\x1bOD": "left",
    b"\x1b[5~": "pgup", b"\x1b[6~": "pgdn",
}
STEPS_MM = (0.01, 0.1, 1.0, 10.0)
ESC_WAIT_S = 0.05  # a lone Esc is one with no sequence following this soon
HELP = ("arrows: X/Y   PgUp/PgDn: Z   [ ]: yaw   + -: step   r: record   Esc: quit")


class Keys:
    """Decodes key presses from a terminal file descriptor into names or characters."""

    def __init__(self, fd: int) -> None:
        self.fd = fd
        self._queue: asyncio.Queue[bytes] = asyncio.Queue()
        self._buf = b""
        asyncio.get_running_loop().add_reader(fd, self._readable)

    def _readable(self) -> None:
        try:
            data = os.read(self.fd, 1024)
        except OSError:
            data = b""
        self._queue.put_nowait(data or b"\x04")  # a closed terminal reads as end of input

    async def _more(self, wait: float | None) -> bool:
        try:
            if wait is None:
                self._buf += await self._queue.get()
            else:
                self._buf += await asyncio.wait_for(self._queue.get(), wait)
        except TimeoutError:
            return False
        return True

    async def next(self) -> str:
        """The next key: a name from KEYS, "esc", or a single character."""
        if not self._buf:
            await self._more(None)
        if self._buf[:1] == b"\x1b":
            while _unfinished(self._buf) and await self._more(ESC_WAIT_S):
                pass
            for seq, name in KEYS.items():
                if self._buf.startswith(seq):
                    self._buf = self._buf[len(seq):]
                    return name
            self._buf = self._buf[1:]
            return "esc"
        char, self._buf = self._buf[:1].decode("latin-1"), self._buf[1:]
        return char

    def close(self) -> None:
        asyncio.get_running_loop().remove_reader(self.fd)


def _unfinished(buf: bytes) -> bool:
    """Whether ``buf`` is the start of a key sequence that has not fully arrived."""
    return any(seq.startswith(buf) and seq != buf for seq in KEYS)


@contextlib.contextmanager
def cbreak(stream: TextIO) -> Iterator[None]:
    """Keys arrive one by one, unechoed; the terminal is restored however we leave."""
    if not stream.isatty():
        yield
        return
    fd = stream.fileno()
    saved = termios.tcgetattr(fd)
    try:
        tty.setcbreak(fd)
        yield
    finally:
        termios.tcsetattr(fd, termios.TCSADRAIN, saved)


class Recorder:
    """Appends labelled positions to a YAML file, rewriting it whole each time."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self.points: list[dict[str, Any]] = []
        if path.exists():
            data = yaml.safe_load(path.read_text()) or {}
            self.points = list(data.get("points", [])) if isinstance(data, dict) else []

    def add(self, label: str, where: dict[str, float]) -> dict[str, Any]:
        entry = {
            "label": label,
            "x": round(where["contact_x"], 4), "y": round(where["contact_y"], 4),
            "z": round(where["z"], 4), "yaw": round(where["yaw"], 4),
            "gantry_x": round(where["x"], 4), "gantry_y": round(where["y"], 4),
        }
        self.points.append(entry)
        tmp = self.path.with_name(self.path.name + ".tmp")
        tmp.write_text(yaml.safe_dump({"points": self.points}, sort_keys=False))
        os.replace(tmp, self.path)
        return entry


def status(where: dict[str, float], step: float, yaw_step: float) -> str:
    return (f"X {where['contact_x']:.3f}  Y {where['contact_y']:.3f}  Z {where['z']:.3f}  "
            f"yaw {where['yaw']:.2f}  step {step:g} mm / {yaw_step:g} deg")


async def jog(marlin: Marlin, out: Path, step: float, yaw_step: float,
              stdin: TextIO = sys.stdin, stdout: TextIO = sys.stdout) -> int:
    """The interactive loop; returns the number of positions recorded."""
    def say(text: str) -> None:
        stdout.write(text + "\n")
        stdout.flush()

    recorder = Recorder(out)
    keys = Keys(stdin.fileno())
    pose = await marlin.position()
    await marlin.move_to(pose)  # a checked, completed move: Z may go down from here
    say(HELP)
    say(status(await marlin.where(), step, yaw_step))
    recorded = 0
    try:
        while True:
            key = await keys.next()
            if key in ("esc", "\x04"):
                break
            try:
                if key in ("+", "="):
                    step = min((s for s in STEPS_MM if s > step), default=step)
                elif key == "-":
                    step = max((s for s in STEPS_MM if s < step), default=step)
                elif key == "r":
                    label = await _read_label(keys, say, stdout, recorded + 1)
                    if label:
                        entry = recorder.add(label, await marlin.where())
                        recorded += 1
                        say(f"recorded {label} at X {entry['x']} Y {entry['y']} Z {entry['z']}"
                            f" in {out}")
                    continue
                elif not await _move(marlin, key, step, yaw_step):
                    continue
            except MarlinError as exc:
                say(f"refused: {exc}")
            say(status(await marlin.where(), step, yaw_step))
    finally:
        keys.close()
    say(f"done: {recorded} position(s) recorded")
    return recorded


async def _move(marlin: Marlin, key: str, step: float, yaw_step: float) -> bool:
    """Carry out a movement key; False if the key is not one."""
    pose = await marlin.position()
    moves = {
        "right": (step, 0.0, 0.0), "left": (-step, 0.0, 0.0),
        "down": (0.0, step, 0.0), "up": (0.0, -step, 0.0),
        "]": (0.0, 0.0, yaw_step), "[": (0.0, 0.0, -yaw_step),
    }
    if key in moves:
        dx, dy, dyaw = moves[key]
        await marlin.move_to(Pose(pose.x + dx, pose.y + dy, pose.theta_deg + dyaw))
        return True
    if key in ("pgup", "pgdn"):
        z = (await marlin.where())["z"]
        await marlin.move_z(z + (step if key == "pgup" else -step))
        return True
    return False


async def _read_label(keys: Keys, say: Any, stdout: TextIO, n: int) -> str:
    """A label typed after ``r`` (Enter accepts, Esc cancels); empty gives ``point-N``."""
    default = f"point-{n}"
    stdout.write(f"label [{default}]: ")
    stdout.flush()
    text = ""
    while True:
        key = await keys.next()
        if key == "esc":
            say(" (cancelled)")
            return ""
        if key in ("\r", "\n"):
            stdout.write("\n")
            return text.strip() or default
        if key in ("\x7f", "\b"):
            text = text[:-1]
            stdout.write("\b \b")
        elif len(key) == 1 and key.isprintable():
            text += key
            stdout.write(key)
        stdout.flush()
