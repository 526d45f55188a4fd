"""The ``labflow`` command. Core subcommands live here; plugins add their own by hook.

Every failure the user can cause ends in one line on stderr and a non-zero exit, never a
traceback. ``LABFLOW_DEBUG=1`` shows the traceback of an unexpected error.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from collections.abc import Sequence
from typing import Any

from labflow import __version__
from labflow.errors import UsageError
from labflow.plugins import PluginError, get_registry
from labflow.recipe import RecipeError
from labflow.tables import format_table

# --- core subcommands -----------------------------------------------------------------------


def _cmd_plugins(args: argparse.Namespace) -> int:
    rows = [(e.plugin, e.kind, e.name) for e in get_registry().rows()]
    if args.json:
        print(json.dumps([dict(zip(("plugin", "kind", "name"), r, strict=True)) for r in rows]))
        return 0
    print(format_table(("plugin", "kind", "name"), rows))
    return 0


def _cmd_check(args: argparse.Namespace) -> int:
    from labflow import recipe

    r = recipe.load_checked(args.recipe).recipe
    print(f"{args.recipe}: ok ({len(r.pipeline)} stages, {len(r.devices)} devices)")
    return 0


def _cmd_schema(args: argparse.Namespace) -> int:
    from labflow.schema import json_schema

    print(json.dumps(json_schema(plugins=get_registry()), indent=2))
    return 0


def _cmd_run(args: argparse.Namespace) -> int:
    from labflow import runner

    return runner.main(args)


def _cmd_export(args: argparse.Namespace) -> int:
    from labflow.store import StoreError, open_existing

    if args.campaign is not None:
        return _export_campaign(args)
    if args.dir is None:
        raise UsageError("export needs a run directory, or --campaign ID with --db")
    try:
        store = open_existing(args.dir, args.db)
    except StoreError as exc:
        raise UsageError(str(exc)) from None
    try:
        n = store.export_csv(args.out)
    except OSError as exc:
        raise UsageError(f"cannot write {args.out}: {exc.strerror}") from None
    finally:
        store.close()
    print(f"{args.out}: {n} measurements")
    return 0


def _export_campaign(args: argparse.Namespace) -> int:
    from labflow.station import export_campaign
    from labflow.storage import is_postgresql, mask

    if args.dir is not None or not args.db or not is_postgresql(args.db):
        raise UsageError("export --campaign takes no run directory and needs --db with a "
                         f"postgresql:// URL{f', not {mask(args.db)!r}' if args.db else ''}")
    try:
        n = export_campaign(args.db, args.campaign, args.out)
    except OSError as exc:
        raise UsageError(f"cannot write {args.out}: {exc.strerror}") from None
    print(f"{args.out}: {n} measurements")
    return 0


def _cmd_campaign(args: argparse.Namespace) -> int:
    from labflow import recipe
    from labflow.campaigns import Queue
    from labflow.storage import is_postgresql, mask

    if not is_postgresql(args.db):
        raise UsageError(f"--db must be a postgresql:// URL, not {mask(args.db)!r}")
    loaded = recipe.load_checked(args.recipe) if args.action == "submit" else None
    queue = Queue(args.db)
    try:
        if loaded is not None:
            print(queue.submit(loaded.recipe.name, loaded.hash, loaded.text, args.slides))
        else:
            status = queue.status(args.id if args.id is not None else queue.latest())
            print(json.dumps(status, indent=2))
    finally:
        queue.close()
    return 0


def _cmd_station(args: argparse.Namespace) -> int:
    from labflow import station
    from labflow.storage import is_postgresql, mask

    if not is_postgresql(args.db):
        raise UsageError(f"--db must be a postgresql:// URL, not {mask(args.db)!r}")
    if args.time_scale is not None and not args.time_scale > 0:
        raise UsageError("--time-scale must be positive")
    return station.main(args)


def _cmd_new_plugin(args: argparse.Namespace) -> int:
    from labflow import scaffold

    root = scaffold.generate(args.name, args.kind, args.dir)
    print(f"{root}: new {scaffold.KINDS[args.kind].label} plugin")
    print(f"next: pip install -e {root} && pytest {root / 'tests'}")
    return 0


def _cmd_bench(args: argparse.Namespace) -> int:
    registry = get_registry()
    if not args.benchmark:  # bare `labflow bench`: what there is to run
        names = registry.names("benchmark")
        rows = [(name, getattr(registry.get("benchmark", name), "help", "")) for name in names]
        print(format_table(("benchmark", "what it measures"), rows))
        print("run one with: labflow bench NAME (labflow bench NAME --help for its options)")
        return 0
    bench: Any = registry.get("benchmark", args.benchmark)  # a Command object, not a factory
    return int(bench.run(args) or 0)


# --- parser ---------------------------------------------------------------------------------


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="labflow", description="Run self-driving, contact-based characterisation labs."
    )
    parser.add_argument("--version", action="version", version=f"labflow {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")

    p = sub.add_parser("plugins", help="list loaded plugins: plugin, kind, name")
    p.add_argument("--json", action="store_true", help="print JSON instead of a table")
    p.set_defaults(func=_cmd_plugins)

    p = sub.add_parser("check", help="validate a recipe (exit 0 if valid, else 1)")
    p.add_argument("recipe", help="recipe YAML file")
    p.set_defaults(func=_cmd_check)

    p = sub.add_parser("schema", help="print the recipe JSON Schema")
    p.set_defaults(func=_cmd_schema)

    p = sub.add_parser("run", help="run a recipe")
    p.add_argument("recipe", help="recipe YAML file")
    p.add_argument("--out", metavar="DIR", help="run directory (default: a new one under runs/)")
    p.add_argument("--resume", metavar="DIR", help="continue a stopped or killed run")
    p.add_argument("--force", action="store_true", help="resume even if the recipe changed")
    p.add_argument("--db", metavar="URL", help="keep the run in this PostgreSQL database "
                   "(postgresql://...; overrides the recipe's output.store)")
    p.add_argument(
        "--time-scale",
        type=float,
        default=None,
        metavar="X",
        help="simulated seconds per wall second (simulated devices only)",
    )
    p.add_argument("--dry-run", action="store_true", help="print the stage graph; touch nothing")
    p.add_argument(
        "--viewer",
        choices=("file", "web", "native"),
        default=None,
        help="file: run.rrd only (the default); web: also serve a web viewer on 127.0.0.1 and "
        "print its URL; native: also open the native viewer",
    )
    p.set_defaults(func=_cmd_run)

    p = sub.add_parser("export", help="write a run's measurements as CSV")
    p.add_argument("dir", nargs="?", help="run directory")
    p.add_argument("--out", required=True, metavar="FILE.csv", help="CSV file to write")
    p.add_argument("--db", metavar="URL", help="the PostgreSQL store the run is kept in")
    p.add_argument("--campaign", type=int, metavar="ID", help="a campaign's measurements, "
                   "with station and slide columns (instead of a run directory)")
    p.set_defaults(func=_cmd_export)

    p = sub.add_parser("campaign", help="a lab's campaign queue in PostgreSQL (docs/lab.md)")
    camp = p.add_subparsers(dest="action", metavar="ACTION", required=True)
    cp = camp.add_parser("submit", help="queue a campaign's slides and print its id")
    cp.add_argument("recipe", help="recipe YAML file")
    cp.add_argument("--db", required=True, metavar="URL", help="the lab's postgresql:// store")
    cp.add_argument("--slides", type=int, default=1, metavar="N", help="slides (default 1)")
    cp.set_defaults(func=_cmd_campaign)
    cp = camp.add_parser("status", help="slides, measurements and stations, as JSON")
    cp.add_argument("id", nargs="?", type=int, help="campaign id (default: the latest)")
    cp.add_argument("--db", required=True, metavar="URL", help="the lab's postgresql:// store")
    cp.set_defaults(func=_cmd_campaign, recipe=None)

    p = sub.add_parser("station", help="run one station: measure a campaign's slides from the "
                       "queue until none is left (docs/lab.md)")
    p.add_argument("recipe", help="the campaign's recipe YAML file")
    p.add_argument("--db", required=True, metavar="URL", help="the lab's postgresql:// store")
    p.add_argument("--campaign", type=int, metavar="ID", help="campaign id (default: the latest)")
    p.add_argument("--name", metavar="NAME", help="station name (default: host-pid)")
    p.add_argument("--out", metavar="DIR", help="where the station's run directories go "
                   "(default: the recipe's output.dir)")
    p.add_argument("--time-scale", type=float, default=None, metavar="X",
                   help="simulated seconds per wall second (simulated devices only)")
    p.set_defaults(func=_cmd_station)

    from labflow.scaffold import KINDS as PLUGIN_KINDS  # stdlib only: keeps --help fast

    p = sub.add_parser("new-plugin", help="generate a working plugin package to start from")
    p.add_argument("name", help="Python package name, e.g. my_probe (registered as my-probe)")
    p.add_argument("--kind", required=True, help=", ".join(PLUGIN_KINDS))
    p.add_argument("--dir", default=".", metavar="D", help="where to create it (default: .)")
    p.set_defaults(func=_cmd_new_plugin)

    registry = get_registry()
    benches = registry.names("benchmark")
    p = sub.add_parser("bench", help="run a benchmark and print a table (bare: list them)")
    p.set_defaults(func=_cmd_bench, benchmark=None)
    bench_sub = p.add_subparsers(dest="benchmark", metavar="NAME")
    for name in benches:
        bench: Any = registry.get("benchmark", name)
        bp = bench_sub.add_parser(name, help=bench.help)
        bench.configure(bp)
        bp.set_defaults(func=_cmd_bench)

    for name in registry.names("command"):
        command: Any = registry.get("command", name)
        cp = sub.add_parser(name, help=command.help)
        command.configure(cp)
        cp.set_defaults(func=lambda a, c=command: int(c.run(a) or 0))
    return parser


MALLOC_VARIABLES = ("MALLOC_ARENA_MAX", "MALLOC_MMAP_THRESHOLD_")


def _tune_malloc() -> None:
    """glibc's heap, set for a day-long campaign (docs/benchmarks.md, "Campaign throughput").

    - Two arenas at most: glibc gives each allocating thread an arena of its own, and the
      worker threads (vision, analysis, instruments) then fragment native memory.
    - Blocks of 1 MiB and more always mapped on their own: by default glibc raises that
      threshold after each large free, up to 32 MiB, so slide-sized arrays come from the heap
      instead, and the holes they leave keep the resident memory high and jumping.

    Left alone when either glibc variable is set (the user tuned it, or a benchmark compares).
    """
    if sys.platform.startswith("linux") and not any(v in os.environ for v in MALLOC_VARIABLES):
        import contextlib
        import ctypes

        with contextlib.suppress(OSError, AttributeError):
            libc = ctypes.CDLL("libc.so.6")
            libc.mallopt(-8, 2)  # M_ARENA_MAX
            libc.mallopt(-3, 1 << 20)  # M_MMAP_THRESHOLD (fixed: no dynamic raising)


def _unexpected(command: str | None, exc: Exception) -> str:
    """One line for an error no check foresaw: what failed and why, never a class name."""
    what = f"'labflow {command}'" if command else "labflow"
    while isinstance(exc, ExceptionGroup) and exc.exceptions:  # the task that failed, not the group
        exc = exc.exceptions[0]
    if isinstance(exc, OSError) and exc.strerror:
        why = f"{exc.strerror}: '{exc.filename}'" if exc.filename else exc.strerror
    else:
        why = str(exc).strip().splitlines()[0] if str(exc).strip() else "no message"
    return f"labflow: {what} failed: {why} (LABFLOW_DEBUG=1 shows the traceback)"


def _close_pipe() -> int:
    """stdout's reader went away (``labflow schema | head``): end quietly, as a pipe expects.

    The Python docs' SIGPIPE note: point stdout at /dev/null so that the interpreter's own
    flush at exit does not fail a second time.
    """
    try:
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
    except (OSError, ValueError):  # stdout is no file descriptor (e.g. captured)
        pass
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    _tune_malloc()
    try:
        try:
            return _dispatch(argv)
        finally:  # also after argparse's --help exits: a closed pipe shows here, not at exit
            sys.stdout.flush()
    except BrokenPipeError:
        return _close_pipe()


def _dispatch(argv: Sequence[str] | None) -> int:
    command: str | None = None
    try:
        parser = build_parser()
        args = parser.parse_args(argv)
        command = args.command
        if not getattr(args, "func", None):
            parser.print_help()
            return 2
        return int(args.func(args) or 0)
    except BrokenPipeError:
        raise
    except (RecipeError, PluginError, UsageError) as exc:
        print(f"labflow: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print("labflow: interrupted", file=sys.stderr)
        return 130
    except Exception as exc:  # a last line of defence: one line, never a traceback
        if os.environ.get("LABFLOW_DEBUG"):
            raise
        print(_unexpected(command, exc), file=sys.stderr)
        return 1


if __name__ == "__main__":
    raise SystemExit(main())
