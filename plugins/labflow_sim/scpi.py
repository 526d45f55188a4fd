"""SCPI message handling for simulated instruments: headers, parameters, the error queue.

* Headers are matched against patterns written as in instrument manuals:
  ``[:SENSe[1]]:CURRent[:DC]:PROTection[:LEVel]``. Upper-case letters are the short form; a
  node matches only its short or its whole long form, in any case. Bracketed nodes are
  optional.
* A message holds ``;``-separated commands. A command that does not start with ``:`` (or
  ``*``) continues from the previous command's path, as SCPI's tree rules say.
* Queries answer in order; a message's answers are joined by ``;`` into one line.
* Errors go to a first-in first-out queue (10 deep, then ``-350,"Queue overflow"``).
"""

from __future__ import annotations

import math
import re
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass

#: SCPI standard errors and the instrument errors the simulators raise.
MESSAGES = {
    0: "No error",
    -100: "Command error",
    -101: "Invalid character",
    -102: "Syntax error",
    -104: "Data type error",
    -108: "Parameter not allowed",
    -109: "Missing parameter",
    -113: "Undefined header",
    -114: "Header suffix out of range",
    -221: "Settings conflict",
    -222: "Data out of range",
    -224: "Illegal parameter value",
    -350: "Queue overflow",
    -363: "Input buffer overrun",
    803: "Output disabled",
}
QUEUE_DEPTH = 10


class ScpiError(Exception):
    """A command failed: its SCPI error code (the message comes from MESSAGES)."""

    def __init__(self, code: int, detail: str = "") -> None:
        super().__init__(f"{code}: {MESSAGES.get(code, '')} {detail}".strip())
        self.code, self.detail = code, detail


def _node_regex(spec: str) -> str:
    """``SENSe[1]`` -> a regex for SENS, SENSE, SENS1 or SENSE1 (case-folded)."""
    m = re.fullmatch(r"([A-Z*]+)([a-z]*)(\[?\d*\]?)", spec)
    if not m:
        raise ValueError(f"bad SCPI node '{spec}'")
    short, rest, suffix = m.groups()
    word = re.escape(short)
    if rest:  # only the short form or the whole long form, never something between
        word = f"(?:{word}|{re.escape(short + rest.upper())})"
    digits = suffix.strip("[]")
    if digits:
        word += f"(?:{digits})" + ("?" if suffix.startswith("[") else "")
    return word


def compile_header(pattern: str) -> re.Pattern[str]:
    """A manual-style header pattern as a regex over ``:NODE:NODE`` (upper case)."""
    if pattern.startswith("*"):
        return re.compile(re.escape(pattern.upper()))
    out, i = "", 0
    while i < len(pattern):
        optional = pattern[i] == "["
        if optional:
            depth, j = 0, i
            while True:  # the matching bracket (a node's own [1] suffix nests inside)
                depth += {"[": 1, "]": -1}.get(pattern[j], 0)
                if depth == 0:
                    break
                j += 1
            inner, i = pattern[i + 1:j], j + 1
        else:
            j = pattern.find("[:", i + 1)
            k = pattern.find(":", i + 1)
            ends = [e for e in (j, k) if e > 0]
            end = min(ends) if ends else len(pattern)
            inner, i = pattern[i:end], end
        node = ":" + _node_regex(inner.lstrip(":"))
        out += f"(?:{node})?" if optional else node
    return re.compile(out)


@dataclass
class Command:
    header: str  # ":SOUR:VOLT" (upper case, full path) or "*IDN"
    query: bool
    params: list[str]


def split_message(message: str) -> list[str]:
    """``;``-separated commands, respecting quoted strings."""
    parts, cur, quote = [], [], ""
    for ch in message:
        if quote:
            quote = "" if ch == quote else quote
        elif ch in "'\"":
            quote = ch
        elif ch == ";":
            parts.append("".join(cur))
            cur = []
            continue
        cur.append(ch)
    parts.append("".join(cur))
    return [p.strip() for p in parts]


def split_params(text: str) -> list[str]:
    """Comma-separated parameters, quotes kept, whitespace stripped."""
    if not text.strip():
        return []
    out, cur, quote = [], [], ""
    for ch in text:
        if quote:
            quote = "" if ch == quote else quote
        elif ch in "'\"":
            quote = ch
        elif ch == ",":
            out.append("".join(cur).strip())
            cur = []
            continue
        cur.append(ch)
    out.append("".join(cur).strip())
    return out


def parse_commands(message: str) -> list[Command]:
    """The commands of one message, each with its full header path (SCPI tree rules)."""
    commands, path = [], ""
    for text in split_message(message):
        if not text:
            continue
        m = re.match(r"([:*]?[A-Za-z][A-Za-z0-9:]*)(\?)?(?:\s+(.*))?$", text, re.S)
        if not m:
            raise ScpiError(-102, text)
        head, query, rest = m.group(1).upper(), bool(m.group(2)), m.group(3) or ""
        if head.startswith("*"):
            commands.append(Command(head, query, split_params(rest)))
            continue
        full = head if head.startswith(":") else path + ":" + head
        path = full.rsplit(":", 1)[0]
        commands.append(Command(full, query, split_params(rest)))
    return commands


Handler = Callable[[list[str]], str | None]


class ScpiTree:
    """Header patterns and their handlers: ``set(params)`` and ``query(params) -> str``."""

    def __init__(self) -> None:
        self._routes: list[tuple[re.Pattern[str], Handler | None, Handler | None]] = []

    def add(self, pattern: str, set_: Handler | None = None,
            query: Handler | None = None) -> None:
        self._routes.append((compile_header(pattern), set_, query))

    def find(self, command: Command) -> Handler:
        for regex, set_, query in self._routes:
            if regex.fullmatch(command.header):
                handler = query if command.query else set_
                if handler is None:
                    raise ScpiError(-113, command.header + ("?" if command.query else ""))
                return handler
        raise ScpiError(-113, command.header)


class ErrorQueue:
    """The instrument's error queue, read with ``:SYSTem:ERRor?``."""

    def __init__(self) -> None:
        self._queue: deque[int] = deque()

    def push(self, code: int) -> None:
        if len(self._queue) >= QUEUE_DEPTH:
            self._queue[-1] = -350
            return
        self._queue.append(code)

    def pop(self) -> str:
        code = self._queue.popleft() if self._queue else 0
        return f'{code},"{MESSAGES.get(code, "Unknown error")}"'

    def clear(self) -> None:
        self._queue.clear()

    def __len__(self) -> int:
        return len(self._queue)

    @property
    def codes(self) -> list[int]:
        return list(self._queue)


# -- parameter helpers ------------------------------------------------------------------------


def one(params: list[str]) -> str:
    if not params:
        raise ScpiError(-109)
    if len(params) > 1:
        raise ScpiError(-108)
    return params[0]


def none(params: list[str]) -> None:
    if params:
        raise ScpiError(-108)


def number(params: list[str], lo: float, hi: float, default: float) -> float:
    """One numeric parameter (NR1/NR2/NR3, or MIN/MAX/DEF), range-checked (-222)."""
    text = one(params).upper()
    named = {"MIN": lo, "MINIMUM": lo, "MAX": hi, "MAXIMUM": hi, "DEF": default,
             "DEFAULT": default}
    if text in named:
        return named[text]
    try:
        value = float(text)
    except ValueError:
        raise ScpiError(-104, text) from None
    if not math.isfinite(value):
        raise ScpiError(-104, text)
    if not lo <= value <= hi:
        raise ScpiError(-222, text)
    return value


def boolean(params: list[str]) -> bool:
    text = one(params).upper()
    if text in ("ON", "1"):
        return True
    if text in ("OFF", "0"):
        return False
    try:
        return float(text) != 0  # SCPI rounds any number: nonzero is ON
    except ValueError:
        raise ScpiError(-104, text) from None


def choice(params: list[str], options: dict[str, str]) -> str:
    """One of ``options`` (manual-style mnemonic -> stored value); -224 otherwise."""
    text = unquote(one(params)).upper()
    for spec, value in options.items():
        if re.fullmatch(_node_regex(spec), text):
            return value
    raise ScpiError(-224, text)


def unquote(text: str) -> str:
    text = text.strip()
    if len(text) >= 2 and text[0] == text[-1] and text[0] in "'\"":
        return text[1:-1]
    return text


def nr3(value: float) -> str:
    """The 2400-series number format: ``+1.234560E-06``."""
    return f"{value:+.6E}"
