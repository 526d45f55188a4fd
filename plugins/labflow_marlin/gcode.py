"""Marlin's line format, and what its replies mean. Pure functions; no I/O.

A host line is ``N<n> <command>*<checksum>``, where the checksum is the XOR of every byte
before the ``*``. Marlin answers each line it takes off its serial buffer with exactly one
``ok``; a line it rejects (bad checksum, or not the next line number) is answered with
``Error:...``, ``Resend: <n>`` and then ``ok``, where ``n`` is the first line it wants again.
"""

from __future__ import annotations

import re

AXES = ("X", "Y", "Z")


def checksum(text: str) -> int:
    """XOR of the bytes of ``text`` (the part of a line before the ``*``)."""
    value = 0
    for byte in text.encode("ascii"):
        value ^= byte
    return value


def frame(n: int, command: str) -> bytes:
    """The numbered, checksummed line for ``command`` as line ``n``, newline included."""
    if "\n" in command or "*" in command or ";" in command:
        raise ValueError(f"a G-code command may not contain newline, '*' or ';': {command!r}")
    body = f"N{n} {command.strip()}"
    return f"{body}*{checksum(body)}\n".encode("ascii")


def number(value: float) -> str:
    """A coordinate as Marlin reads it: fixed point, no exponent, trailing zeros trimmed."""
    text = f"{value:.4f}".rstrip("0").rstrip(".")
    return "0" if text in ("-0", "") else text


def move(feed_mm_min: float, **axes: float) -> str:
    """``G1`` to absolute ``axes`` (letters as keywords) at feedrate ``F`` (units/min)."""
    words = " ".join(f"{letter}{number(v)}" for letter, v in axes.items())
    return f"G1 {words} F{number(feed_mm_min)}"


_RESEND = re.compile(r"^(?:Resend|rs)\s*:?\s*N?(\d+)", re.IGNORECASE)
_POSITION = re.compile(r"([A-Z])\s*:\s*(-?\d+(?:\.\d*)?)")


def is_ok(line: str) -> bool:
    """Whether a reply line acknowledges one host line (``ok`` or ``ok N5 P15 B3``)."""
    return line == "ok" or line.startswith("ok ")


def is_busy(line: str) -> bool:
    """Marlin's keepalive while a long command runs (``echo:busy: processing``)."""
    return line.startswith("echo:busy")


def resend_line(line: str) -> int | None:
    """The line number a ``Resend:`` reply asks for, else None."""
    match = _RESEND.match(line)
    return int(match.group(1)) if match else None


def parse_position(lines: list[str]) -> dict[str, float] | None:
    """Axis positions from an ``M114`` reply (``X:1.00 Y:2.00 Z:3.00 A:0.00 Count X:...``).

    Only the part before ``Count`` counts: after it come raw stepper counts, not millimetres.
    """
    for line in lines:
        if "X:" not in line or "Y:" not in line:
            continue
        head = line.split("Count", 1)[0]
        values = {axis: float(v) for axis, v in _POSITION.findall(head)}
        if "X" in values and "Y" in values:
            return values
    return None
