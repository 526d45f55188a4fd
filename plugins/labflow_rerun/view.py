"""``labflow view DIR``: open a finished run's recording, natively or in a browser."""

from __future__ import annotations

import argparse
import re
import sys
from pathlib import Path

from labflow.errors import UsageError


def recordings(run_dir: Path) -> list[Path]:
    """run.rrd, then run-2.rrd, run-3.rrd ... (one per session of a resumed run)."""
    if not run_dir.is_dir():
        raise UsageError(f"{run_dir}: no such run directory")
    found = [p for p in run_dir.glob("run*.rrd") if re.fullmatch(r"run(-\d+)?\.rrd", p.name)]
    if not found:
        raise UsageError(f"{run_dir}: no run.rrd here (was the run recorded with the rerun sink?)")
    return sorted(found, key=lambda p: int(p.stem.partition("-")[2] or 1))


class ViewCommand:
    help = "open a run's Rerun recording in the native viewer, or serve it with --web"

    def configure(self, parser: argparse.ArgumentParser) -> None:
        from labflow_rerun.viewer import DEFAULT_WEB_PORT

        parser.add_argument("dir", type=Path, help="run directory (holds run.rrd)")
        parser.add_argument(
            "--web", action="store_true", help="serve a web viewer on 127.0.0.1 and print its URL"
        )
        parser.add_argument(
            "--port",
            type=int,
            default=DEFAULT_WEB_PORT,
            help=f"web viewer port (default {DEFAULT_WEB_PORT}; 0: any free port)",
        )

    def run(self, args: argparse.Namespace) -> int:
        from labflow_rerun import viewer as viewers

        paths = recordings(args.dir)
        if not 0 <= args.port <= 65535:
            raise UsageError(f"--port {args.port}: not a TCP port")
        try:
            if args.web:
                child = viewers.start_web(paths, web_port=args.port)
                print(f"web viewer at {child.url}  (Ctrl-C stops it)", flush=True)
            else:
                child = viewers.start_native(paths)
        except viewers.ViewerError as exc:
            hint = "" if args.web else f" (try: labflow view {args.dir} --web)"
            raise UsageError(f"{exc}{hint}") from None
        failure = None
        try:
            if child.proc.wait() != 0:  # it ran, then failed (we never stopped it)
                failure = f"the {child.kind} viewer exited: {child.reason()}"
        except KeyboardInterrupt:
            print("", file=sys.stderr)
        finally:
            child.stop()
        if failure:
            raise UsageError(failure)
        return 0
