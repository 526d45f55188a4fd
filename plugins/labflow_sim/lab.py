"""The simulated lab as one device: every simulator started on the running event loop.

A recipe declares it first and points real drivers at its addresses::

    devices:
      lab:    {plugin: sim-lab, params: {seed: 3, faults: {rates: {marlin: {corrupt: 0.01}}}}}
      motion: {plugin: marlin, params: {port: "${lab.marlin}"}}
      smu:    {plugin: keithley, params: {resource: "${lab.keithley}"}}

It is also a slide handler (the ``SlideHandler`` protocol) for campaigns: ``present(batch)``
puts a fresh slide (the next seed) under the camera at the imaging station, which holds one
slide; ``load(batch)`` moves the presented slide onto the probe bed, taking
``slide_exchange_s`` of modelled time, where it lies off its imaged pose by the bench's
exchange error. The bench's errors are drawn from the slide seed, or from ``bench_seed``
where one is given: a robot of its own (a lab's station), the same errors whatever slide it
opens with. The slide the lab opens with is on the bed and under the camera already, so a
one-slide recipe never calls either (it is imaged where it is probed); a campaign's load of it
takes no time but is an exchange all the same. Each presented slide's truth is written to
``<truth>/slides/<batch>/``.

``addresses`` holds ``marlin``, ``leds`` and ``profilometer`` (stable links to ptys),
``keithley`` (a VISA resource), ``camera`` (``sim://camera``, in-process only: the imaging
station's), ``bed_camera`` (``sim://bed-camera``: the same camera over the bed, which sees a
loaded slide where its exchange put it, ``labflow_sim.bedcamera``, and the probe tips and a
fiducial plate, ``labflow_sim.bedmarks``) and ``truth``
(the truth directory, with ``events.jsonl``). Tests and benchmarks reach the physics through
``lab.slide``, ``lab.truth``, ``lab.gantry`` and the simulators themselves.
"""

from __future__ import annotations

import asyncio
import json
import math
import shutil
import tempfile
from collections.abc import Collection
from pathlib import Path
from typing import Any

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, create_model

from labflow import clock
from labflow.errors import UsageError
from labflow_sim import bedmarks, contact
from labflow_sim.config import SimConfig, load_sim_config
from labflow_sim.faults import FaultPlan
from labflow_sim.gantry import Gantry
from labflow_sim.gauge import Gauge
from labflow_sim.head import ProbeHead
from labflow_sim.ivlaw import IvLaw
from labflow_sim.keithley import KeithleySim
from labflow_sim.leds import LedBoard
from labflow_sim.marlin import MarlinSim
from labflow_sim.realism import BenchErrors, Exchange
from labflow_sim.truth import ContactsFile, TruthLog, contact_line, dump_truth
from labflow_sim.wire import PtyPort

_CAMERAS: dict[str, Any] = {}  # sim://camera addresses of the labs open in this process
_OPEN: list[SimLab] = []  # the labs open in this process


def open_labs() -> list[SimLab]:
    """The simulated labs open in this process."""
    return list(_OPEN)


def _same_pose(intended: Any, pose: Any) -> bool:
    """Whether a touchdown's intended contact is a measurement's pose (to G-code precision)."""
    return (abs(intended.x - pose.x) < 1e-3 and abs(intended.y - pose.y) < 1e-3
            and abs(intended.theta_deg - pose.theta_deg) < 1e-3)


def _free_address(base: str) -> str:
    """``base``, or ``base/2``, ``base/3``... when labs open in this process hold it."""
    return next(a for a in (base, *(f"{base}/{i}" for i in range(2, 99))) if a not in _CAMERAS)


def camera_at(address: str) -> Any:
    """The ``SimCamera`` an open lab serves at ``address``."""
    try:
        return _CAMERAS[address]
    except KeyError:
        known = ", ".join(_CAMERAS) or "none is open"
        raise UsageError(f"no simulated camera at '{address}' ({known})") from None


class SimLab:
    """Slide, truth log, gantry and the four wire simulators, opened and closed together."""

    # The imaging station and the bed are separate places: presenting the next slide waits for
    # the bed to take the last one, so the two must not share the device's lock.
    separately_guarded = ("present", "load")
    # The keys of ``addresses`` once open, for `labflow check` to resolve ``${lab.key}``.
    address_keys = ("marlin", "keithley", "leds", "profilometer", "camera", "bed_camera",
                    "truth")

    def __init__(self, config: SimConfig | None = None, truth_dir: str | Path | None = None,
                 truth_maps: bool = True, truth_camera: bool = False,
                 in_process: bool = True, slide_exchange_s: float = 30.0,
                 bench_seed: int | None = None) -> None:
        self.config = config or SimConfig()
        self.bench_seed = bench_seed  # None: the bench is the slide seed's (one lab, one seed)
        self.slide_exchange_s = slide_exchange_s
        # batch -> slide at the imaging station, until it is loaded: a campaign holds at most
        # two slides (the bed's and the station's), never every slide it has seen.
        self._presented: dict[str, Any] = {}
        self._presented_count = 0
        self._loaded: set[str] = set()
        self._station_free: asyncio.Event | None = None
        self.truth_dir = Path(truth_dir) if truth_dir else None
        self.truth_maps, self.truth_camera = truth_maps, truth_camera
        self.in_process = in_process  # clients on this loop: hand them every byte at once
        self.addresses: dict[str, str] = {}
        self.ports: dict[str, PtyPort] = {}
        self._dir: Path | None = None
        self._keep_in: Path | None = None
        self._open = False

    # -- life cycle --

    async def open(self) -> None:
        from labflow_sim.bedcamera import BedCamera
        from labflow_sim.render import SimCamera
        from labflow_sim.slide import Slide

        cfg = self.config
        self._dir = Path(tempfile.mkdtemp(prefix="labflow-sim-"))
        truth_dir = self.truth_dir or self._dir / "truth"
        truth_dir.mkdir(parents=True, exist_ok=True)
        (truth_dir / "events.jsonl").unlink(missing_ok=True)
        self.slide = await asyncio.to_thread(Slide.generate, cfg.slide)
        seed = self.slide.config.seed
        self.camera = SimCamera(self.slide, cfg.camera, cfg.resolve_look(seed))
        # The bed's camera: the same model and mount over the bed, its own frame stream.
        self.bed_camera = BedCamera(self.slide, cfg.camera, cfg.resolve_look(seed),
                                    seed=seed + 0xBED)
        await asyncio.to_thread(dump_truth, self.slide, truth_dir,
                                self.camera if self.truth_camera else None, self.truth_maps)
        self.truth = TruthLog(truth_dir / "events.jsonl")
        self.slide.log = self.truth
        self.bench = self._resolve_bench(seed)
        self._exchanges: list[dict] = []
        self._write_bench(truth_dir)
        self.contacts = ContactsFile(truth_dir / "contacts.jsonl")
        self._batch: str | None = None  # the batch on the bed, in a campaign
        self._pending: list[dict] = []  # touchdowns lifted, waiting for their measurement
        # (nominal intent, pose) of every claimed touchdown: a later touchdown at the same
        # command that no measurement claims (a reference re-measure) was meant for that pose.
        self._meant: list[tuple[Any, Any, Any]] = []
        self._contact_rng = np.random.default_rng([seed, 0xC0C8])  # poor contacts' noise
        self.head = ProbeHead(cfg.head.r0_mm, cfg.head.probe_mm)
        self.gantry = Gantry(self.slide, self.head, self.truth,
                             cfg.marlin.damage_overtravel_mm, cfg.marlin.bed_z_mm, self.bench,
                             on_contact=self._contact_truth)
        self.faults = FaultPlan(cfg.faults, self.truth, seed)
        self.bed_marks = bedmarks.install(self)  # the tips and the fiducial plate, seen

        marlin_port = self._port("marlin")
        self.marlin = MarlinSim(cfg.marlin, self.gantry, marlin_port.write_line,
                                marlin_port.flush_input)
        self._wire(marlin_port, self.marlin.on_line, self.marlin.halt, self.marlin.boot)
        leds_port = self._port("leds")
        self.leds = LedBoard(cfg.leds, leds_port.write_line, self.faults, self.truth,
                             self.bench.led_loss_pct_per_h)
        self._wire(leds_port, self.leds.on_line, self.leds.unplugged, self.leds.start)
        gauge_port = self._port("profilometer")
        self.gauge = Gauge(cfg.profilometer, self.gantry, gauge_port.write_line, seed)
        self._wire(gauge_port, self.gauge.on_line, self.gauge.unplugged, self.gauge.start)
        # Films that are not ohmic, where the config asks for them (None: all are).
        self.iv = IvLaw(cfg.iv, seed, self._film_under_probe) if cfg.iv.active else None
        self.keithley = KeithleySim(cfg.keithley, self.conductance, self.faults, self.truth, seed,
                                    self.iv)
        await self.keithley.start()

        for port in self.ports.values():
            port.open()
        self.marlin.start()
        self.leds.start()
        self.gauge.start()
        self.faults.start()
        camera = _free_address("sim://camera")
        _CAMERAS[camera] = self.camera
        bed_camera = _free_address("sim://bed-camera")
        _CAMERAS[bed_camera] = self.bed_camera
        self.addresses = {
            "marlin": str(marlin_port.link),
            "keithley": self.keithley.resource,
            "leds": str(leds_port.link),
            "profilometer": str(gauge_port.link),
            "camera": camera,
            "bed_camera": bed_camera,
            "truth": str(truth_dir),
        }
        self._open = True
        _OPEN.append(self)
        self._truth_dir = truth_dir
        self._camera_address = camera
        self._opened_slide: Any = self.slide  # presented as the first batch
        self._station_free = asyncio.Event()
        self.truth.record("lab_open", clock.get().now(), seed=seed, addresses=self.addresses)
        contact.opened(self)  # plugin simulators may read its probe's contact

    # -- slide exchange (the SlideHandler protocol) --

    async def present(self, batch: str) -> dict[str, Any]:
        """Put batch's slide under the camera, once the last one presented has been loaded."""
        from labflow_sim.render import SimCamera
        from labflow_sim.slide import Slide

        if batch in self._presented or batch in self._loaded:
            raise ValueError(f"slide '{batch}' was presented already")
        if self._presented_count:
            assert self._station_free is not None
            await self._station_free.wait()  # the imaging station holds one slide
            self._station_free.clear()
        if self._opened_slide is not None:
            slide, self._opened_slide = self._opened_slide, None
        else:
            cfg = self.config.slide
            seed = cfg.seed + self._presented_count
            slide = await asyncio.to_thread(Slide.generate, cfg.model_copy(update={"seed": seed}))
            look = self.config.resolve_look(seed)
            _CAMERAS[self._camera_address] = SimCamera(slide, self.config.camera, look)
        self._presented[batch] = slide
        self._presented_count += 1
        await asyncio.to_thread(dump_truth, slide, self._truth_dir / "slides" / batch,
                                None, self.truth_maps)
        self.truth.record("slide_presented", clock.get().now(), batch=batch,
                          seed=slide.config.seed)
        return {"slide_seed": slide.config.seed}

    async def load(self, batch: str) -> None:
        """Move batch's presented slide onto the probe bed (the probe must be up)."""
        if batch in self._loaded:
            return
        slide = self._presented.get(batch)
        if slide is None:
            raise ValueError(f"slide '{batch}' was never presented to the camera")
        # Every loaded slide lies on the bed as its exchange put it; the slide the lab opened
        # with is on the bed already, so its load takes no modelled time (as before).
        exchange = self._exchange(slide)
        self.gantry.load(slide, exchange)  # refuses with the probe down, before any time
        self._exchanges.append({"batch": batch, "seed": slide.config.seed,
                                "dx_mm": exchange.dx, "dy_mm": exchange.dy,
                                "rotation_deg": exchange.rotation_deg,
                                "center_mm": list(exchange.center)})
        self._write_bench(self._truth_dir)
        self.bed_camera.put(slide, exchange, self.config.resolve_look(slide.config.seed))
        if slide is not self.slide:
            await clock.get().sleep(self.slide_exchange_s)
            slide.log = self.truth
            self.slide = slide
            self.camera = camera_at(self._camera_address)
        self._loaded.add(batch)
        self._batch = batch
        del self._presented[batch]  # on the bed now; the one before it can be freed
        assert self._station_free is not None
        self._station_free.set()
        self.truth.record("slide_loaded", clock.get().now(), batch=batch, seed=slide.config.seed)

    # -- the bench's truth --

    def _resolve_bench(self, seed: int) -> BenchErrors:
        """The bench: the slide seed's, or robot ``bench_seed``'s errors with events of its
        own for this slide (so a station's robot keeps its errors from slide to slide)."""
        if self.bench_seed is None:
            return self.config.resolve_bench(seed)
        events = int(np.random.SeedSequence([self.bench_seed, seed]).generate_state(1)[0])
        return self.config.resolve_bench(self.bench_seed, events)

    def _exchange(self, slide: Any) -> Exchange:
        """Where the next exchange puts ``slide`` on the bed, against where it was imaged."""
        dx, dy, rot = self.bench.exchange_pose(len(self._exchanges))
        g = slide.glass_mm
        return Exchange(dx, dy, rot, (0.5 * (g[0] + g[2]), 0.5 * (g[1] + g[3])))

    def _write_bench(self, truth_dir: Path) -> None:
        doc = {"seed": self.bench.seed, "bench_seed": self.bench_seed,
               "errors": self.bench.summary(),
               "exchanges": self._exchanges}
        (truth_dir / "bench.json").write_text(json.dumps(doc, indent=1))

    def _contact_truth(self, touch: dict) -> None:
        """A lift ended a touchdown: keep what it really did until its measurement names it."""
        self._pending.append({**touch, "slide": self.slide, "batch": self._batch,
                              "intensity": self.leds.intensity(asyncio.get_running_loop().time())})

    def measured(self, film: str, pose_index: int, pose: Any) -> None:
        """The run stored a measurement of ``film``'s pose ``pose_index`` at contact ``pose``:
        its touchdowns (those intended there) go to ``contacts.jsonl`` named by it, with any
        touchdown before them that no measurement claimed.

        A driver that corrects the arm (an arm model from ``calibrate --auto``) sends another
        machine position than the nominal arm's for the same pose, so when no touchdown's
        nominal intent is the pose, the last touchdowns at one machine position (the contact
        and its re-seats) are the measurement's, and its pose is what they were meant for."""
        mine = [k for k, t in enumerate(self._pending) if _same_pose(t["intended"], pose)]
        if not mine and self._pending:
            last = self._pending[-1]["intended"]
            k = len(self._pending)
            while k and _same_pose(self._pending[k - 1]["intended"], last):
                k -= 1
            mine = list(range(k, len(self._pending)))
            for t in self._pending[k:]:
                self._meant.append((t["batch"], t["intended"], pose))
                t["intended"] = pose
        if mine:
            self._flush(mine[-1] + 1, film, pose_index, set(mine))

    def _flush(self, upto: int, film: str | None = None, pose: int | None = None,
               claimed: Collection[int] = ()) -> None:
        for k, touch in enumerate(self._pending[:upto]):
            named = k in claimed
            if not named:
                touch = {**touch, "intended": self._meant_for(touch["batch"], touch["intended"])}
            line = contact_line(touch["slide"], self.head.probe_mm, touch,
                                film if named else None, pose if named else None)
            line["intensity"] = touch["intensity"]
            if touch["batch"] is not None:
                line["slide"] = touch["batch"]
            self.contacts.append(line)
        del self._pending[:upto]

    def _meant_for(self, batch: Any, nominal: Any) -> Any:
        """The pose a claimed touchdown on this slide at this command was meant for (the same
        yaw, within a backlash's reach), or the nominal intent when there is none."""
        near = [(math.hypot(n.x - nominal.x, n.y - nominal.y), pose)
                for b, n, pose in self._meant
                if b == batch and abs(n.theta_deg - nominal.theta_deg) < 1e-3]
        near = [(d, pose) for d, pose in near if d < 0.2]
        return min(near, key=lambda item: item[0])[1] if near else nominal

    def keep_truth_in(self, directory: Path) -> None:
        """Copy the truth to ``directory`` as well when the lab closes (a run's sim-truth)."""
        self._keep_in = directory

    def _port(self, name: str) -> PtyPort:
        assert self._dir is not None
        port = PtyPort(name, self._dir / name, self.faults, on_line=lambda raw: None,
                       sync_delivery=self.in_process)
        self.ports[name] = port
        return port

    @staticmethod
    def _wire(port: PtyPort, on_line: Any, on_unplug: Any, on_replug: Any) -> None:
        port.on_line, port.on_unplug, port.on_replug = on_line, on_unplug, on_replug

    async def close(self) -> None:
        if not self._open:
            return
        self._open = False
        contact.closed(self)
        self.faults.stop()
        self.marlin.halt()
        self.leds.stop_serving()
        self.gauge.stop_serving()
        for port in self.ports.values():
            port.close()
        await self.keithley.stop()
        for key in ("camera", "bed_camera"):
            _CAMERAS.pop(self.addresses.get(key, ""), None)
        if self in _OPEN:
            _OPEN.remove(self)
        self._flush(len(self._pending))  # touchdowns no measurement claimed
        self.truth.record("lab_close", clock.get().now())
        await asyncio.sleep(0)  # let the cancelled tasks finish
        if self._keep_in is not None:
            await asyncio.to_thread(shutil.copytree, self._truth_dir, self._keep_in,
                                    dirs_exist_ok=True)
        if self._dir is not None:  # the links, and the truth unless it was kept elsewhere
            if self.truth_dir is None:
                self.truth.keep_in_memory()  # its file goes with the directory
            shutil.rmtree(self._dir, ignore_errors=True)

    async def __aenter__(self) -> SimLab:
        await self.open()
        return self

    async def __aexit__(self, *exc: Any) -> None:
        await self.close()

    # -- physics the instruments share --

    def conductance(self, t: float) -> float:
        """Siemens between the probe's tips at loop time ``t``: 0 unless the circuit is closed."""
        state = self.gantry.probe()
        if not state.closed:
            return 0.0
        g_dark, g_ph = self.slide.conductance_along(state.a, state.b)
        g = float(g_dark + self.leds.illumination(t) * g_ph)
        contact = self.gantry.contact
        return g if contact is None else contact.reading(g, self._contact_rng)

    def _film_under_probe(self) -> int:
        """The index of the film the whole contact line lies on, -1 when there is none."""
        state = self.gantry.probe()
        return int(self.slide.segment_film(state.a, state.b)) if state.closed else -1

    def events(self, kind: str | None = None) -> list[dict]:
        """The truth log's events so far, optionally of one kind."""
        return [e for e in self.truth.events if kind is None or e["kind"] == kind]


# -- the device plugins ------------------------------------------------------------------------

# The sim-lab plugin's params: any config section inline (each overrides the file's), plus:
_SECTIONS = {name: (f.annotation | None, None) for name, f in SimConfig.model_fields.items()}
LabParams = create_model(
    "LabParams",
    __config__=ConfigDict(extra="forbid"),
    config=(str | None, Field(None, description="simulator config file (YAML)")),
    seed=(int | None, Field(None, description="slide seed (default: the config's)")),
    truth_dir=(str | None, Field(None, description="keep the truth here (default: a temp dir)")),
    truth_maps=(bool, Field(True, description="write maps.npz (about 2 s)")),
    truth_camera=(bool, Field(False, description="write camera.json and labels.png")),
    slide_exchange_s=(float, Field(30.0, ge=0, description="modelled time to exchange slides")),
    bench_seed=(int | None, Field(None, ge=0, description="the robot's own seed: its bench "
                                  "errors (default: the slide seed's)")),
    **_SECTIONS,
)


def lab_config(config: str | None = None, seed: int | None = None,
               **sections: Any) -> SimConfig:
    """A config file's ``SimConfig`` with inline sections and a seed laid over it."""
    try:
        base = load_sim_config(config) if config else SimConfig()
        chosen = {k: v for k, v in sections.items() if v is not None}
        cfg = SimConfig.model_validate({**dict(base), **chosen})
        if seed is not None:
            cfg = cfg.model_copy(update={"slide": cfg.slide.model_copy(update={"seed": seed})})
    except ValueError as exc:
        raise UsageError(f"sim-lab: {str(exc).splitlines()[0]}") from None
    return cfg


def make_lab(config: str | None = None, seed: int | None = None, truth_dir: str | None = None,
             truth_maps: bool = True, truth_camera: bool = False, slide_exchange_s: float = 30.0,
             bench_seed: int | None = None, **sections: Any) -> SimLab:
    """The ``sim-lab`` device: the whole simulated lab, opened in-process by the run."""
    return SimLab(lab_config(config, seed, **sections), truth_dir, truth_maps, truth_camera,
                  slide_exchange_s=slide_exchange_s, bench_seed=bench_seed)


make_lab.Params = LabParams  # type: ignore[attr-defined]
make_lab.address_keys = SimLab.address_keys  # type: ignore[attr-defined]


class CameraParams(BaseModel):
    model_config = ConfigDict(extra="forbid")
    address: str = Field("sim://camera", description="the lab's camera address")
    exposure_s: float = Field(0.05, ge=0, description="modelled exposure per frame")


class SimCameraDevice:
    """The ``sim-camera`` device: the lab's camera, in-process (cameras are not on a wire)."""

    Params = CameraParams

    def __init__(self, address: str = "sim://camera", exposure_s: float = 0.05) -> None:
        self.address, self.exposure_s = address, exposure_s
        self.camera: Any = None

    async def open(self) -> None:
        self.camera = camera_at(self.address)

    async def capture(self) -> np.ndarray:
        # Looked up each time: a campaign's lab puts a new slide under the camera.
        self.camera = camera_at(self.address)
        await clock.get().sleep(self.exposure_s)
        return await self.camera.capture()
