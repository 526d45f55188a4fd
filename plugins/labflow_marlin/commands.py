"""``labflow motion --port PORT home | move X Y [YAW] | where | jog``: bench bring-up.

Coordinates are the contact point's (DESIGN.md section 5), so what ``move`` and ``jog`` show
and record is directly usable as poses and touch-off points. A fresh connection does not
know where the gantry is, so ``move`` and ``jog`` home first unless ``--no-home`` says the
controller stayed homed since an earlier session (its own position is then trusted).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

from labflow.errors import UsageError, first_problem

ACTIONS = ("home", "move", "where", "jog")


class MotionCommand:
    help = "bench bring-up of a Marlin robot: home, move, where, jog"

    def configure(self, parser: argparse.ArgumentParser) -> None:
        parser.add_argument("--port", required=True, help="serial port (or simulator pty)")
        parser.add_argument("--config", metavar="FILE",
                            help="YAML of marlin device params, or a recipe with a marlin device")
        parser.add_argument("--baudrate", type=int, help="serial speed (default 250000)")
        parser.add_argument("--yaw-axis", choices=("A", "B", "C", "E"), help="yaw's G-code letter")
        parser.add_argument("--r0", type=float, metavar="MM", help="contact arm length")
        sub = parser.add_subparsers(dest="action", metavar="ACTION", required=True)
        sub.add_parser("home", help="home every axis (G28) and print the position")
        p = sub.add_parser("move", help="move the contact point to X Y [YAW] (mm, deg)")
        p.add_argument("x", type=_number, help="contact point X, mm")
        p.add_argument("y", type=_number, help="contact point Y, mm")
        p.add_argument("yaw", type=_number, nargs="?", default=0.0, help="yaw, degrees (0)")
        p.add_argument("--no-home", action="store_true", help="trust the controller's position")
        sub.add_parser("where", help="print X, Y, Z and yaw (M114)")
        p = sub.add_parser("jog", help="move with the keyboard and record positions")
        p.add_argument("--out", default="points.yaml", metavar="FILE",
                       help="YAML file the recorded positions are appended to")
        p.add_argument("--step", type=float, default=1.0, help="starting step, mm")
        p.add_argument("--yaw-step", type=float, default=5.0, help="yaw step, degrees")
        p.add_argument("--no-home", action="store_true", help="trust the controller's position")

    def run(self, args: argparse.Namespace) -> int:
        from labflow import clock
        from labflow_marlin.driver import Marlin, MarlinParams

        params = _params(args)
        try:
            settings = MarlinParams(**params)
        except ValueError as exc:
            raise UsageError(f"marlin settings: {first_problem(exc)}") from None
        marlin = Marlin(**settings.model_dump())
        if args.action == "move":
            pose = _pose(args)
            problem = marlin.check_pose(pose)
            if problem:
                raise UsageError(
                    f"move to ({pose.x:g}, {pose.y:g}, {pose.theta_deg:g}): {problem}; "
                    "nothing was sent"
                )
        return clock.RealClock().run(lambda: _session(marlin, args))


async def _session(marlin: Any, args: argparse.Namespace) -> int:
    from labflow_marlin.link import MarlinError

    try:
        await marlin.open()
        try:
            return await _act(marlin, args)
        finally:
            await marlin.close()
    except MarlinError as exc:
        raise UsageError(str(exc)) from None


async def _act(marlin: Any, args: argparse.Namespace) -> int:
    action = args.action
    if action == "where":
        print(_describe(await marlin.where()))
        return 0
    if action == "home" or not args.no_home:
        await marlin.home()
    else:
        await marlin.adopt_position()
    if action == "move":
        await marlin.move_to(_pose(args))
    if action == "jog":
        from labflow_marlin.jog import cbreak, jog

        with cbreak(sys.stdin):
            await jog(marlin, Path(args.out), args.step, args.yaw_step)
        return 0
    print(_describe(await marlin.where()))
    return 0


def _describe(where: dict[str, float]) -> str:
    return (f"X {where['x']:.3f}  Y {where['y']:.3f}  Z {where['z']:.3f}  yaw {where['yaw']:.3f}"
            f"  (contact point X {where['contact_x']:.3f}  Y {where['contact_y']:.3f})")


def _params(args: argparse.Namespace) -> dict[str, Any]:
    params: dict[str, Any] = {}
    if args.config:
        params = _load_config(Path(args.config))
    params["port"] = args.port
    for flag, key in (("baudrate", "baudrate"), ("yaw_axis", "yaw_axis"), ("r0", "r0_mm")):
        value = getattr(args, flag)
        if value is not None:
            params[key] = value
    return params


def _load_config(path: Path) -> dict[str, Any]:
    """Marlin params from a YAML mapping, or from the first marlin device of a recipe."""
    import yaml

    try:
        data = yaml.safe_load(path.read_text())
    except OSError as exc:
        raise UsageError(f"cannot read {path}: {exc.strerror}") from None
    except yaml.YAMLError as exc:
        raise UsageError(f"{path}: not valid YAML ({str(exc).splitlines()[0]})") from None
    if not isinstance(data, dict):
        raise UsageError(f"{path}: expected a mapping of marlin params")
    devices = data.get("devices")
    if isinstance(devices, dict):
        for spec in devices.values():
            if isinstance(spec, dict) and spec.get("plugin") == "marlin":
                return dict(spec.get("params") or {})
        raise UsageError(f"{path}: the recipe declares no 'marlin' device")
    return dict(data)


def _number(text: str) -> float:
    try:
        return float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number: '{text}'") from None


def _pose(args: argparse.Namespace) -> Any:
    from labflow.geometry import Pose

    return Pose(args.x, args.y, args.yaw)
