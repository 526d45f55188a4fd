"""Viewer modes: a web viewer on 127.0.0.1 only, a native one that fails safely, `labflow view`."""

from __future__ import annotations

import argparse
import logging
import os
import re
import signal
import socket
import subprocess
import sys
import time
import urllib.request
from pathlib import Path
from urllib.parse import parse_qs, urlparse

import numpy as np
import pytest

from labflow import cli, runner
from labflow import recipe as recipes
from labflow.geometry import PolygonRegion
from labflow.protocols import Event, Film
from labflow_rerun.sink import RerunSink

ROOT = Path(__file__).resolve().parents[2]
LINUX = sys.platform.startswith("linux")
linux_only = pytest.mark.skipif(not LINUX, reason="reads listening sockets from /proc/net")


def listen_addresses(port: int) -> set[str]:
    """The local addresses listening on ``port``, from the kernel's own socket tables."""
    found = set()
    for table, width in (("/proc/net/tcp", 8), ("/proc/net/tcp6", 32)):
        if not os.path.exists(table):
            continue
        for line in Path(table).read_text().splitlines()[1:]:
            local, state = line.split()[1], line.split()[3]
            addr, hex_port = local.split(":")
            if state == "0A" and int(hex_port, 16) == port:  # 0A: LISTEN
                raw = bytes.fromhex(addr)
                if width == 8:
                    found.add(socket.inet_ntop(socket.AF_INET, raw[::-1]))
                else:  # four host-order 32-bit words
                    words = b"".join(raw[i : i + 4][::-1] for i in range(0, 16, 4))
                    found.add(socket.inet_ntop(socket.AF_INET6, words))
    return found


def ports_of(url: str) -> tuple[int, int]:
    """(web port, gRPC port) of a web viewer URL."""
    page = urlparse(url)
    proxy = urlparse(parse_qs(page.query)["url"][0])
    assert page.hostname == proxy.hostname == "127.0.0.1"
    return page.port, proxy.port


def films_event() -> Event:
    square = PolygonRegion(np.array([[0, 0], [4, 0], [4, 4], [0, 4]], float))
    return Event("films", {"batch": "0", "films": [Film("A1", square, (2, 2))]})


@linux_only
def test_web_mode_serves_on_loopback_only_records_run_rrd_and_reaps_its_server(
    probe_run, read_rrd, capsys
):
    sink = RerunSink(probe_run, viewer="web", web_port=0)
    url = re.search(r"web viewer at (\S+)", capsys.readouterr().err).group(1)
    web, grpc = ports_of(url)
    assert listen_addresses(web) == {"127.0.0.1"}
    assert listen_addresses(grpc) == {"127.0.0.1"}
    with urllib.request.urlopen(url, timeout=10) as page:
        assert page.status == 200 and b"<canvas" in page.read()
    sink.handle(films_event())
    sink.close()
    assert listen_addresses(web) == set() and listen_addresses(grpc) == set()
    assert "/slide/0/films/A1" in read_rrd(probe_run.run_dir / "run.rrd")
    assert "labflow view" in capsys.readouterr().err  # how to see it again


@linux_only
def test_a_native_viewer_without_a_display_is_detached_with_one_warning(
    probe_run, read_rrd, monkeypatch, caplog
):
    for name in ("DISPLAY", "WAYLAND_DISPLAY", "WAYLAND_SOCKET"):
        monkeypatch.delenv(name, raising=False)
    with caplog.at_level(logging.WARNING, logger="labflow.rerun"):
        sink = RerunSink(probe_run, viewer="native")
        sink.handle(films_event())
        sink.close()
    warnings = [r.getMessage() for r in caplog.records if r.name == "labflow.rerun"]
    assert len(warnings) == 1
    assert "native viewer" in warnings[0] and "detached" in warnings[0]
    assert "\n" not in warnings[0]
    assert "/slide/0/films/A1" in read_rrd(probe_run.run_dir / "run.rrd")


def test_view_names_a_missing_directory_or_recording_in_one_line(tmp_path, capsys):
    assert cli.main(["view", str(tmp_path / "nope")]) == 1
    assert capsys.readouterr().err.strip().endswith("nope: no such run directory")
    assert cli.main(["view", str(tmp_path)]) == 1
    err = capsys.readouterr().err
    assert "no run.rrd here" in err and len(err.strip().splitlines()) == 1


@linux_only
def test_view_without_a_display_says_so_and_points_at_web(probe_run, monkeypatch, capsys):
    RerunSink(probe_run).close()
    for name in ("DISPLAY", "WAYLAND_DISPLAY", "WAYLAND_SOCKET"):
        monkeypatch.delenv(name, raising=False)
    assert cli.main(["view", str(probe_run.run_dir)]) == 1
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1
    assert "native viewer exited" in err and "--web" in err


@linux_only
def test_view_web_serves_a_finished_run_on_loopback_until_interrupted(probe_run):
    sink = RerunSink(probe_run)
    sink.handle(films_event())
    sink.close()
    proc = subprocess.Popen(
        [sys.executable, "-m", "labflow", "view", str(probe_run.run_dir), "--web", "--port", "0"],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        line = proc.stdout.readline()
        url = re.search(r"web viewer at (\S+)", line).group(1)
        web, grpc = ports_of(url)
        assert listen_addresses(web) == listen_addresses(grpc) == {"127.0.0.1"}
        with urllib.request.urlopen(url, timeout=10) as page:
            assert page.status == 200
        proc.send_signal(signal.SIGINT)
        assert proc.wait(timeout=15) == 0, proc.stderr.read()
        assert listen_addresses(web) == listen_addresses(grpc) == set()
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()


def test_the_viewer_option_reaches_every_rerun_sink_without_changing_the_recipe_hash():
    loaded = recipes.load(ROOT / "recipes" / "photoconductivity.yaml")
    before = loaded.hash
    params = dict(loaded.recipe.stream.sinks[0].params)
    runner.apply_viewer(loaded, "web")
    sinks = loaded.recipe.stream.sinks
    assert [s.plugin for s in sinks] == ["rerun"]
    assert sinks[0].params == {**params, "viewer": "web"}
    assert loaded.hash == before


def test_the_viewer_option_adds_a_rerun_sink_to_a_recipe_without_one(tmp_path):
    text = (ROOT / "recipes" / "demo.yaml").read_text()
    assert "rerun" not in text
    path = tmp_path / "demo.yaml"
    path.write_text(text)
    loaded = recipes.load(path)
    runner.apply_viewer(loaded, "native")
    assert [(s.plugin, s.params) for s in loaded.recipe.stream.sinks] == [
        ("rerun", {"viewer": "native"})
    ]


@linux_only
def test_a_run_asked_for_a_native_viewer_without_a_display_warns_once_and_finishes(
    tmp_path, read_rrd, monkeypatch, capsys, caplog
):
    for name in ("DISPLAY", "WAYLAND_DISPLAY", "WAYLAND_SOCKET"):
        monkeypatch.delenv(name, raising=False)
    text = (ROOT / "recipes" / "demo.yaml").read_text()
    recipe = tmp_path / "demo.yaml"
    recipe.write_text(text.replace("grid: {rows: 5, cols: 8,", "grid: {rows: 1, cols: 2,"))
    args = argparse.Namespace(
        recipe=str(recipe),
        out=str(tmp_path / "run"),
        resume=None,
        force=False,
        time_scale=1e6,
        dry_run=False,
        viewer="native",
    )
    with caplog.at_level(logging.WARNING, logger="labflow"):
        assert runner.main(args) == 0
    warnings = [r.getMessage() for r in caplog.records if r.levelno >= logging.WARNING]
    assert len(warnings) == 1 and "native viewer" in warnings[0]
    assert "finished" in capsys.readouterr().out
    rows = read_rrd(tmp_path / "run" / "run.rrd")
    assert sum(p.startswith("/slide/0/contacts/") for p in rows) == 12  # 2 films x 6 poses


@linux_only
def test_labflow_run_viewer_web_prints_the_url_and_leaves_no_server_behind(tmp_path, read_rrd):
    _, extra = cli.build_parser().parse_known_args(["run", "x.yaml", "--viewer", "web"])
    if extra:
        pytest.skip("labflow run has no --viewer option yet (labflow/cli.py, see docs/rerun.md)")
    text = (ROOT / "recipes" / "demo.yaml").read_text()
    recipe = tmp_path / "demo.yaml"
    recipe.write_text(text.replace("grid: {rows: 5, cols: 8,", "grid: {rows: 1, cols: 2,"))
    run_dir = tmp_path / "run"
    proc = subprocess.run(
        [sys.executable, "-m", "labflow", "run", str(recipe), "--out", str(run_dir)]
        + ["--time-scale", "1e6", "--viewer", "web"],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 0, proc.stderr
    web, grpc = ports_of(re.search(r"web viewer at (\S+)", proc.stderr).group(1))
    assert f"labflow view {run_dir} --web" in proc.stderr
    assert listen_addresses(web) == listen_addresses(grpc) == set()
    rows = read_rrd(run_dir / "run.rrd")
    assert sum(p.startswith("/slide/0/contacts/") for p in rows) == 12


KEEP_SERVING = """
import sys
import time
from labflow.protocols import FieldSpec, MeasurementSchema, RunInfo
from labflow_rerun.sink import RerunSink

schema = MeasurementSchema(fields={"x": FieldSpec("float")})
RerunSink(RunInfo(sys.argv[1], "t", 0, schema), viewer="web", web_port=0).close()
print("labflow: the run is done", flush=True)
"""


def _read_until(fd: int, text: str, timeout_s: float = 30.0) -> str:
    """What a terminal shows, read until ``text`` appears (or the time is up)."""
    import select

    seen, deadline = "", time.monotonic() + timeout_s
    while text not in seen and time.monotonic() < deadline:
        ready, _, _ = select.select([fd], [], [], 0.2)
        if ready:
            try:
                seen += os.read(fd, 4096).decode(errors="replace")
            except OSError:  # the other end closed
                break
    return seen


@linux_only
def test_on_a_terminal_the_web_viewer_serves_on_after_the_run_until_ctrl_c(tmp_path):
    """The page must not fail when the run ends: the server stays until Ctrl-C, then goes."""
    master, slave = os.openpty()
    proc = subprocess.Popen(
        [sys.executable, "-c", KEEP_SERVING, str(tmp_path)],
        stdin=slave,
        stdout=slave,
        stderr=slave,
        env={**os.environ, "PYTHONPATH": os.pathsep.join([str(ROOT), str(ROOT / "plugins")])},
    )
    os.close(slave)
    try:
        shown = _read_until(master, "Ctrl-C stops it")
        assert "the run is done" in shown  # the program is through ...
        assert "the run is over; the web viewer at" in shown, shown
        web, grpc = ports_of(re.search(r"web viewer at (\S+) still", shown).group(1))
        assert proc.poll() is None  # ... and still serving
        assert listen_addresses(web) == listen_addresses(grpc) == {"127.0.0.1"}
        proc.send_signal(signal.SIGINT)
        assert proc.wait(timeout=15) == 0
        assert f"reopen: labflow view {tmp_path} --web" in _read_until(master, "--web", 5)
        assert listen_addresses(web) == listen_addresses(grpc) == set()
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        os.close(master)
