"""Rerun viewer child processes: the web viewer served on 127.0.0.1 only, or the native viewer.

Both run the ``rerun`` binary shipped in rerun-sdk (not the Python wrapper script, which would
put a second process between us and the viewer). Every child is bound to the loopback
interface, started in its own process group, and reaped: by :meth:`ViewerProcess.stop`, at
interpreter exit, and on Linux by the kernel if this process dies without either.

A viewer may outlive the run it shows (:func:`keep_until_exit`): a web page whose server has gone
shows "Data source failed", which must not be how a finished run looks. Such a viewer serves on
once the program is done, until Ctrl-C (or, native, until its window is closed); only on a
terminal, where someone can press Ctrl-C.
"""

from __future__ import annotations

import atexit
import contextlib
import os
import re
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from collections.abc import Sequence
from pathlib import Path
from urllib.parse import quote

LOOPBACK = "127.0.0.1"
DEFAULT_WEB_PORT = 9090
STARTUP_S = 20.0  # the web server is quick; a cold native viewer on a slow disk is not
NATIVE_SETTLE_S = 1.5  # a native viewer without a display exits just after it starts listening
STOP_S = 3.0

_live: set[ViewerProcess] = set()
_kept: dict[ViewerProcess, str] = {}  # viewers that serve on after their run: how to reopen it


class ViewerError(Exception):
    """A viewer could not start; the message is one line for the person at the terminal."""


def rerun_executable() -> str:
    """The rerun binary: ``RERUN_CLI_PATH``, the one inside rerun-sdk, else ``rerun`` on PATH."""
    if os.environ.get("RERUN_CLI_PATH"):
        return os.environ["RERUN_CLI_PATH"]
    try:
        import rerun_cli
    except ImportError:
        rerun_cli = None
    if rerun_cli is not None:
        here = Path(rerun_cli.__file__).parent
        suffix = ".exe" if sys.platform.startswith("win") else ""
        for candidate in (here / "Rerun.app" / "Contents" / "MacOS" / "Rerun", here / "rerun"):
            candidate = candidate.with_name(candidate.name + suffix)
            if candidate.exists():
                return str(candidate)
    found = shutil.which("rerun")
    if found is None:
        raise ViewerError("the rerun viewer is not installed (pip install rerun-sdk)")
    return found


def free_port(preferred: int = 0) -> int:
    """``preferred`` when it is free on 127.0.0.1 (0: any), else a free port the OS picks."""
    for port in (preferred, 0) if preferred else (0,):
        with socket.socket() as s:
            try:
                s.bind((LOOPBACK, port))
            except OSError:
                continue
            return s.getsockname()[1]
    raise ViewerError("no free TCP port on 127.0.0.1")


def grpc_url(port: int) -> str:
    return f"rerun+http://{LOOPBACK}:{port}/proxy"


class ViewerProcess:
    """One running rerun child; ``grpc_port`` is where a live recording connects (if any)."""

    def __init__(
        self, kind: str, args: list[str], grpc_port: int | None, web_port: int | None = None
    ) -> None:
        self.kind, self.grpc_port, self.web_port = kind, grpc_port, web_port
        # a file, not a pipe: a pipe nobody reads fills up and stalls the viewer; closed in stop()
        self._log = tempfile.TemporaryFile()  # noqa: SIM115
        self.proc = subprocess.Popen(
            args,
            stdin=subprocess.DEVNULL,
            stdout=self._log,
            stderr=subprocess.STDOUT,
            start_new_session=True,  # a terminal's Ctrl-C reaches us, and we stop it in order
            preexec_fn=_die_with_parent,
        )
        _live.add(self)

    @property
    def grpc_url(self) -> str | None:
        return grpc_url(self.grpc_port) if self.grpc_port else None

    @property
    def url(self) -> str | None:
        """The page to open for a web viewer: it connects itself to our gRPC proxy."""
        if self.web_port is None:
            return None
        return f"http://{LOOPBACK}:{self.web_port}/?url={quote(self.grpc_url, safe='')}"

    def alive(self) -> bool:
        return self.proc.poll() is None

    def wait_ready(self, timeout_s: float = STARTUP_S, settle_s: float = 0.0) -> None:
        """Return once our child listens on its ports; raise :class:`ViewerError` if it died."""
        ports = [p for p in (self.grpc_port, self.web_port) if p]
        deadline = time.monotonic() + timeout_s
        while not all(_listening(p) for p in ports):
            if not self.alive():
                self._fail()
            if time.monotonic() > deadline:
                self.stop()
                raise ViewerError(f"the {self.kind} viewer did not start in {timeout_s:.0f} s")
            time.sleep(0.05)
        end = time.monotonic() + settle_s
        while time.monotonic() < end:
            if not self.alive():
                self._fail()
            time.sleep(0.05)
        if not self.alive():
            self._fail()

    def reason(self) -> str:
        """The child's own last error line, without colour codes."""
        self._log.seek(0)
        text = self._log.read().decode(errors="replace")
        lines = [x for x in (_ANSI.sub("", y).strip() for y in text.splitlines()) if x]
        errors = [x for x in lines if "error" in x.lower()]
        line = (errors or lines or [f"exit status {self.proc.returncode}"])[-1]
        return _SOURCE_REF.sub("", line).removeprefix("Error: ").rstrip(".")

    def _fail(self) -> None:
        reason = self.reason()
        self.stop()
        raise ViewerError(f"the {self.kind} viewer exited: {reason}")

    def stop(self) -> None:
        """Terminate the child's process group; kill it if it lingers."""
        _live.discard(self)
        _kept.pop(self, None)
        if self.alive():
            _signal_group(self.proc, signal.SIGTERM)
            try:
                self.proc.wait(STOP_S)
            except subprocess.TimeoutExpired:
                _signal_group(self.proc, signal.SIGKILL)
                self.proc.wait()
        self._log.close()


def start_web(paths: Sequence[Path] = (), web_port: int = DEFAULT_WEB_PORT) -> ViewerProcess:
    """Serve the web viewer and a gRPC proxy on 127.0.0.1; ``paths`` are .rrd files to show."""
    grpc, web = free_port(), free_port(web_port)
    args = [rerun_executable(), "--serve-web", "--bind", LOOPBACK, "--port", str(grpc)]
    args += ["--web-viewer-port", str(web), *map(str, paths)]
    viewer = _spawn("web", args, grpc, web)
    viewer.wait_ready()
    return viewer


def start_native(paths: Sequence[Path] = ()) -> ViewerProcess:
    """The native viewer: showing ``paths``, or listening (on 127.0.0.1) for a live recording.

    A viewer given files serves nothing, so it is ready once it has outlived its start-up.
    """
    args = [rerun_executable(), "--bind", LOOPBACK]
    grpc = None if paths else free_port()
    if paths:
        args += [str(p) for p in paths]
    else:
        args += ["--port", str(grpc), "--expect-data-soon"]
    viewer = _spawn("native", args, grpc)
    viewer.wait_ready(settle_s=NATIVE_SETTLE_S)
    return viewer


def _spawn(kind: str, args: list[str], grpc: int | None, web: int | None = None) -> ViewerProcess:
    try:
        return ViewerProcess(kind, args, grpc, web)
    except OSError as exc:
        raise ViewerError(f"cannot start the {kind} viewer: {exc.strerror or exc}") from None


def _listening(port: int) -> bool:
    with contextlib.suppress(OSError), socket.create_connection((LOOPBACK, port), timeout=0.2):
        return True
    return False


def _signal_group(proc: subprocess.Popen, sig: int) -> None:
    with contextlib.suppress(ProcessLookupError, PermissionError):
        os.killpg(proc.pid, sig)


_ANSI = re.compile(r"\x1b\[[0-9;]*m")
_SOURCE_REF = re.compile(r"\s*(os error )?at \S+\.rs:\d+:")  # the viewer's own source line


def _load_prctl():
    if not sys.platform.startswith("linux"):
        return None
    import ctypes

    try:
        return ctypes.CDLL(None, use_errno=True).prctl  # loaded now: the child must not dlopen
    except (OSError, AttributeError):
        return None


_PRCTL = _load_prctl()
_PR_SET_PDEATHSIG = 1


def _die_with_parent() -> None:
    """In the child, before exec: the kernel sends SIGTERM if we die without cleaning up.

    (Strictly, when the thread that started the child ends; sinks and commands start viewers
    on the main thread.)
    """
    if _PRCTL is not None:
        _PRCTL(_PR_SET_PDEATHSIG, int(signal.SIGTERM))


def on_terminal() -> bool:
    """Whether someone is at a terminal to press Ctrl-C: stdin and stdout are both a tty."""
    streams = (sys.stdin, sys.stdout)
    return all(s is not None and s.isatty() for s in streams)


def keep_until_exit(viewer: ViewerProcess, reopen: str) -> None:
    """Let ``viewer`` serve on after its run, until Ctrl-C once the program is done.

    ``reopen`` is the line printed when it stops: how to see the recording again.
    """
    _kept[viewer] = reopen


@atexit.register
def _stop_all() -> None:
    for viewer in list(_live):
        viewer.stop()


@atexit.register  # registered after _stop_all, so it runs first (atexit runs in reverse)
def serve_kept_viewers() -> None:
    """Keep the kept viewers until Ctrl-C (or until they exit), then stop them."""
    kept = {v: line for v, line in _kept.items() if v.alive()}
    if not kept:
        return
    for viewer in kept:
        if viewer.url:
            what = f"the web viewer at {viewer.url} still shows it; Ctrl-C stops it"
        else:
            what = "the native viewer still shows it; close it or press Ctrl-C"
        print(f"labflow: the run is over; {what}", file=sys.stderr, flush=True)
    try:
        for viewer in kept:
            viewer.proc.wait()
    except KeyboardInterrupt:
        print("", file=sys.stderr)
    finally:
        for viewer, reopen in kept.items():
            viewer.stop()
            print(reopen, file=sys.stderr, flush=True)
