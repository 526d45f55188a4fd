"""The lab as a device plugin, and ``labflow sim serve`` as a process."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time

import pytest
import serial

import labflow_sim
from labflow.clock import SimClock
from labflow.engine import DeviceGuard, instantiate, resolve_addresses
from labflow.errors import UsageError
from labflow.plugins import Registry, make_manager

SMALL = {"slide": {"rows": 1, "cols": 2}}


def test_the_sim_lab_device_opens_every_simulator_and_lends_its_addresses():
    registry = Registry(make_manager(extra=[labflow_sim], load_entry_points=False))
    factory = registry.get("device", "sim-lab")
    camera_factory = registry.get("device", "sim-camera")

    async def main():
        lab = instantiate(factory, {"seed": 3, "truth_maps": False, **SMALL,
                                    "camera": {"width": 160, "height": 120}})
        await lab.open()
        try:
            devices = {"lab": DeviceGuard("lab", lab)}
            params = resolve_addresses({"port": "${lab.marlin}", "resource": "${lab.keithley}",
                                        "camera": "${lab.camera}"}, devices)
            camera = instantiate(camera_factory, {"address": params["camera"]})
            await camera.open()
            frame = await camera.capture()
            truth = os.listdir(lab.addresses["truth"])
            return dict(lab.addresses), params, frame.shape, truth, lab.slide.config.seed
        finally:
            await lab.close()

    addresses, params, shape, truth, seed = SimClock(1e5).run(main)
    assert set(addresses) == {"marlin", "keithley", "leds", "profilometer", "camera",
                              "bed_camera", "truth"}
    assert addresses["bed_camera"] == "sim://bed-camera"
    assert params["port"] == addresses["marlin"] and params["resource"].startswith(
        "TCPIP::127.0.0.1::") and params["resource"].endswith("::SOCKET")
    assert addresses["camera"] == "sim://camera" and shape == (120, 160, 3)
    assert {"slide.json", "events.jsonl"} <= set(truth) and seed == 3
    for name in ("marlin", "leds", "profilometer"):
        assert not os.path.exists(addresses[name])  # closed: the links are gone


def test_sim_lab_params_are_checked_and_a_bad_one_is_one_line():
    from labflow_sim.lab import LabParams, make_lab

    with pytest.raises(ValueError, match="keithley cannot have a 'hang' fault"):
        LabParams.model_validate(
            {"faults": {"events": [{"device": "keithley", "kind": "hang", "at_s": 1}]}})
    with pytest.raises(UsageError, match="sim-lab: .*cannot read"):
        make_lab(config="no/such/config.yaml")


def _serve(tmp_path, *args: str, config_text: str = "") -> subprocess.Popen:
    config = tmp_path / "lab.yaml"
    config.write_text("slide: {rows: 1, cols: 2}\n" + config_text)
    return subprocess.Popen(
        [sys.executable, "-m", "labflow", "sim", "serve", "--config", str(config), *args],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
        env={**os.environ, "PYTHONUNBUFFERED": "1"})


def test_sim_serve_prints_one_json_line_serves_and_stops_on_sigterm(tmp_path, visa):
    proc = _serve(tmp_path, "--seed", "2", "--time-scale", "20", "--truth", str(tmp_path / "t"))
    try:
        addresses = json.loads(proc.stdout.readline())
        with serial.Serial(addresses["marlin"], 250000, timeout=10) as port:
            port.write(b"M115\n")
            firmware = port.readline().decode()
        with serial.Serial(addresses["leds"], 115200, timeout=10) as port:
            port.write(b"ID?\n")
            leds = port.readline().decode().strip()
        k = visa(addresses["keithley"])
        idn = k.query("*IDN?")
        k.close()
        proc.send_signal(signal.SIGTERM)
        rc = proc.wait(timeout=20)
        rest = proc.stdout.read()
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert firmware.startswith("FIRMWARE_NAME:Marlin 2.")
    assert leds == "ID LABFLOW-LEDS 1.0 CHANNELS 4"
    assert idn.startswith("KEITHLEY INSTRUMENTS INC.,MODEL 2400")
    assert rc == 0 and rest == ""  # exactly one line on stdout
    assert not os.path.exists(addresses["marlin"])
    events = [json.loads(x) for x in (tmp_path / "t" / "events.jsonl").read_text().splitlines()]
    assert events[0]["kind"] == "lab_open" and events[-1]["kind"] == "lab_close"
    assert json.loads((tmp_path / "t" / "slide.json").read_text())["config"]["seed"] == 2


def test_sim_serve_refuses_a_bad_time_scale_in_one_line(tmp_path):
    proc = _serve(tmp_path, "--time-scale", "0")
    out, err = proc.communicate(timeout=60)
    assert proc.returncode == 1 and out == ""
    assert err.strip().splitlines() == [err.strip()] and "--time-scale must be positive" in err


def test_real_time_serving_keeps_pace_with_the_wall_clock(tmp_path):
    """At time scale 1 a 0.5 s move takes about 0.5 s of wall time."""
    proc = _serve(tmp_path, "--time-scale", "1", config_text="marlin: {require_homing: false}\n")
    try:
        addresses = json.loads(proc.stdout.readline())
        with serial.Serial(addresses["marlin"], 250000, timeout=20) as port:
            for line in (b"G1 X25 F6000\n",):
                port.write(line)
                while port.readline().strip() != b"ok":
                    pass
            t0 = time.monotonic()
            port.write(b"M400\n")
            while port.readline().strip() != b"ok":
                pass
            wall = time.monotonic() - t0
    finally:
        proc.send_signal(signal.SIGINT)
        proc.wait(timeout=20)
    assert 0.4 < wall < 1.5  # never faster than the modelled 0.45 s; a loaded host may lag


def test_an_unclaimed_touchdown_at_a_measured_command_is_scored_against_that_pose():
    # With the arm model on, a touchdown's nominal intent is not its pose; an LED reference
    # re-measure (no measurement of its own) revisits a claimed pose at the same yaw, a
    # backlash's reach from its first command, and takes that pose; on another slide, or at
    # another yaw, it keeps its nominal intent.
    from labflow.geometry import Pose
    from labflow_sim.lab import SimLab

    lab = SimLab()
    meant = Pose(30.0, 20.0, 12.0)
    lab._meant = [("0", Pose(30.3, 20.1, 11.2), meant)]
    assert lab._meant_for("0", Pose(30.35, 20.05, 11.2)) == meant
    for batch, nominal in (("1", Pose(30.35, 20.05, 11.2)), ("0", Pose(30.35, 20.05, 14.0)),
                           ("0", Pose(30.8, 20.1, 11.2))):
        assert lab._meant_for(batch, nominal) == nominal
