"""pytest fixtures for plugin authors (registered through the ``pytest11`` entry point).

Installing labflow gives every pytest run these fixtures; nothing heavy is imported until a
test asks for one.

* ``labflow_sim_lab``: a running simulated lab; ``.addresses`` holds its serial ports and
  VISA resources by device name. Mark a test with
  ``@pytest.mark.labflow_sim_lab(seed=3, slide={"rows": 2, "cols": 3})`` to choose its params.
* ``labflow_run_dir``: a fresh, not yet existing run directory.
* ``labflow_run_recipe``: ``run(recipe, plugins=(), time_scale=None) -> RunResult`` through
  the real engine, into ``labflow_run_dir``.
* ``labflow_expect_serial`` / ``labflow_expect_scpi``: ``peer = make(script)`` starts a
  scripted instrument on a pty (``peer.port``) or a TCP socket (``peer.resource``); a script
  is a list of ``(bytes sent, bytes answered)`` or a recorded file. Any difference, missing
  reply or leftover fails the test (at ``peer.verify()``, or at teardown).
* ``labflow_recorder``: ``Recorder.serial(port)`` / ``Recorder.tcp(host, port)`` /
  ``Recorder.visa(resource)``, closed at teardown; ``rec.save(path)`` writes a script.
* ``postgresql``: a throwaway PostgreSQL server for the session (``.url()``, ``.env()``,
  ``.new_database()``); skips, saying why, where the server binaries are not installed.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest


def pytest_configure(config: pytest.Config) -> None:
    config.addinivalue_line(
        "markers", "labflow_sim_lab(**params): params of the labflow_sim_lab fixture's lab"
    )


@pytest.fixture
def labflow_sim_lab(request: pytest.FixtureRequest) -> Iterator[Any]:
    """A simulated lab served on its own thread; ``.addresses``, ``.lab``, ``.call(fn)``."""
    from labflow.testing.lab import LabServer

    marker = request.node.get_closest_marker("labflow_sim_lab")
    params = {"seed": 0, **(marker.kwargs if marker else {})}
    with LabServer(params) as server:
        yield server


@pytest.fixture
def labflow_run_dir(tmp_path: Path) -> Path:
    """Where a run may write; it does not exist yet (a run refuses to overwrite one)."""
    return tmp_path / "run"


@pytest.fixture
def labflow_run_recipe(labflow_run_dir: Path) -> Callable[..., Any]:
    """``run(recipe, plugins=(), time_scale=None)``: a :class:`RunResult` of a real run."""
    from labflow.testing.runner import run_recipe

    def run(recipe: str | Path, plugins: tuple = (), time_scale: float | None = None) -> Any:
        return run_recipe(recipe, labflow_run_dir, plugins=plugins, time_scale=time_scale)

    return run


def _peers(kind: str) -> Iterator[Callable[..., Any]]:
    from labflow.testing import wire

    cls = wire.ExpectedSerial if kind == "serial" else wire.ExpectedSCPI
    peers: list[Any] = []

    def make(script: Any, **options: Any) -> Any:
        if isinstance(script, str | Path):
            script = wire.load_script(script)
        peers.append(cls(script, **options))
        return peers[-1]

    yield make
    try:
        for peer in peers:
            if not peer.verified:
                peer.verify()
    finally:
        for peer in peers:
            peer.close()


@pytest.fixture
def labflow_expect_serial() -> Iterator[Callable[..., Any]]:
    """``make(script, needs_reply=every_line)``: a scripted serial instrument (``.port``)."""
    yield from _peers("serial")


@pytest.fixture
def labflow_expect_scpi() -> Iterator[Callable[..., Any]]:
    """``make(script, needs_reply=scpi_query)``: a scripted SCPI instrument (``.resource``)."""
    yield from _peers("scpi")


@pytest.fixture
def labflow_recorder() -> Iterator[Any]:
    """The :class:`~labflow.testing.record.Recorder` class; recorders made here are closed."""
    from labflow.testing.record import Recorder

    made: list[Recorder] = []

    class Tracked(Recorder):
        def __init__(self, *args: Any, **kwargs: Any) -> None:
            super().__init__(*args, **kwargs)
            made.append(self)

    yield Tracked
    for rec in made:
        rec.close()


# The server fixture lives in its own module; importing it here registers it with pytest.
from labflow.testing.postgres import postgresql  # noqa: E402, F401
