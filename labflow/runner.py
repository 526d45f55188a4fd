"""``labflow run``: from a recipe file to a finished (or safely stopped) run directory.

Signals: in a terminal, the first Ctrl-C pauses at the next safe point (the make-safe hooks run,
then a prompt offers resume or stop) and a second one stops at once. Without a terminal,
SIGINT or SIGTERM stops at once. Either way the make-safe sequence runs, everything committed
stays committed, and ``--resume DIR`` continues the run.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import logging
import signal
import sqlite3
import sys
import threading
import time
from pathlib import Path
from typing import Any

from labflow import clock as clocks
from labflow import recipe as recipes
from labflow import userfiles
from labflow.engine import Engine, Outcome, State, compile_recipe
from labflow.errors import RunAlreadyFinished, UsageError
from labflow.progress import Progress
from labflow.storage import is_postgresql, mask
from labflow.store import DB_NAME, damaged

EXIT_STOPPED = 3


def _setup_logging() -> None:
    root = logging.getLogger("labflow")
    if not root.handlers:
        handler = logging.StreamHandler(sys.stderr)
        handler.setFormatter(logging.Formatter("labflow: %(levelname)s: %(message)s"))
        root.addHandler(handler)
        root.setLevel(logging.WARNING)


def new_run_dir(parent: str | Path, name: str) -> Path:
    """A fresh directory under ``parent`` named after the recipe and the start time."""
    stamp = time.strftime("%Y%m%d-%H%M%S")
    base = Path(parent) / f"{name}-{stamp}"
    path, n = base, 1
    while path.exists():
        n += 1
        path = base.with_name(f"{base.name}-{n}")
    return path


def apply_viewer(loaded: recipes.LoadedRecipe, viewer: str) -> None:
    """Point the recipe's rerun sinks at ``viewer``, adding one if the recipe has none.

    Only the parsed recipe changes, never its text, so the recipe hash (and --resume) hold.
    """
    from labflow.plugins import get_registry

    if "rerun" not in get_registry().names("sink"):
        raise UsageError("--viewer needs the rerun sink, which is not installed")
    stream = loaded.recipe.stream
    sinks = [
        s.model_copy(update={"params": {**s.params, "viewer": viewer}})
        if s.plugin == "rerun"
        else s
        for s in stream.sinks
    ]
    if not any(s.plugin == "rerun" for s in sinks):
        sinks.append(recipes.SinkSpec(plugin="rerun", params={"viewer": viewer}))
    loaded.recipe = loaded.recipe.model_copy(
        update={"stream": stream.model_copy(update={"sinks": sinks})}
    )


def apply_store(loaded: recipes.LoadedRecipe, url: str) -> None:
    """Keep the run in the database at ``url`` (``--db``), whatever the recipe's output.store.

    Only the parsed recipe changes, so the recipe hash holds. The URL may carry a password
    (it is the user's, not the recipe file's); it is shown masked, never in full.
    """
    if not is_postgresql(url):
        raise UsageError(f"--db must be a postgresql:// URL, not {mask(url)!r}")
    output = loaded.recipe.output.model_copy(update={"store": url})
    loaded.recipe = loaded.recipe.model_copy(update={"output": output})


def main(args: argparse.Namespace) -> int:
    _setup_logging()
    loaded = recipes.load_checked(args.recipe)
    if getattr(args, "db", None):
        apply_store(loaded, args.db)
    if getattr(args, "viewer", None) and not args.dry_run:
        apply_viewer(loaded, args.viewer)
    graph = compile_recipe(loaded)
    if args.dry_run:
        print(graph.describe())
        return 0
    spec = loaded.recipe.clock
    if args.time_scale is not None and not spec.simulated:
        raise UsageError("--time-scale applies only to recipes with a simulated clock")
    if args.time_scale is not None and not args.time_scale > 0:
        raise UsageError("--time-scale must be positive")
    # A real clock has no time scale (the recipe's default one is for simulated runs).
    clock = clocks.make(spec.simulated, (args.time_scale or spec.time_scale) if spec.simulated
                        else None)
    if not args.resume:  # a folder that cannot be made is one line, before anything opens
        userfiles.output_dir(args.out or loaded.recipe.output.dir, "run directory")
    if args.resume:
        run_dir = Path(args.resume)
        if not run_dir.is_dir():
            raise UsageError(f"{run_dir}: no labflow run to resume here")
    elif args.out:
        run_dir = Path(args.out)
        if (run_dir / "store.sqlite").exists():
            raise UsageError(f"{run_dir} already holds a run; use --resume {run_dir}")
    else:
        run_dir = new_run_dir(loaded.recipe.output.dir, loaded.recipe.name)
    interactive = sys.stdin.isatty() and sys.stdout.isatty()
    engine = Engine(
        graph,
        run_dir,
        clock,
        resume=bool(args.resume),
        force=args.force,
        progress=Progress(),
    )
    try:
        outcome = clock.run(lambda: run_with_signals(engine, interactive))
    except RunAlreadyFinished as done:
        print(f"labflow: {done}")
        return 0
    except sqlite3.DatabaseError as exc:
        raise damaged(run_dir / DB_NAME, exc) or exc from None
    write_summary(run_dir, outcome.summary)
    print_result(run_dir, outcome)
    if outcome.state is State.FAILED:
        return 1
    return EXIT_STOPPED if outcome.state is State.STOPPED else 0


async def run_with_signals(engine: Engine, interactive: bool) -> Outcome:
    loop = asyncio.get_running_loop()
    presses = 0

    def on_interrupt() -> None:
        nonlocal presses
        presses += 1
        if interactive and presses == 1 and engine.state is State.RUNNING:
            engine.progress.suspend()
            print("\nlabflow: pausing at the next safe point (Ctrl-C again stops)", file=sys.stderr)
            engine.progress.resume()
            engine.request_pause()
        else:
            engine.stop_now()

    if interactive:
        engine.on_pause = lambda: _prompt(engine)
    installed = []
    for sig in (signal.SIGINT, signal.SIGTERM):
        try:
            handler = on_interrupt if sig is signal.SIGINT else engine.stop_now
            loop.add_signal_handler(sig, handler)
            installed.append(sig)
        except (NotImplementedError, RuntimeError, ValueError):  # not the main thread
            pass
    try:
        return await engine.run()
    finally:
        for sig in installed:
            loop.remove_signal_handler(sig)


async def _prompt(engine: Engine) -> str:
    """Ask resume-or-stop on the terminal without blocking the loop (a daemon thread reads)."""
    loop = asyncio.get_running_loop()
    answer: asyncio.Future[str] = loop.create_future()

    def read() -> None:
        try:
            text = input("labflow: paused, contact made safe. [r]esume or [s]top? ")
        except EOFError:
            text = "s"
        def give() -> None:
            if not answer.done():
                answer.set_result(text.strip().lower())

        loop.call_soon_threadsafe(give)

    threading.Thread(target=read, daemon=True).start()
    stop_wait = asyncio.ensure_future(engine.wait_stop())
    waiting: set[asyncio.Future[Any]] = {answer, stop_wait}
    done, _ = await asyncio.wait(waiting, return_when=asyncio.FIRST_COMPLETED)
    stop_wait.cancel()
    if answer in done and answer.result().startswith("r"):
        return "resume"
    return "stop"


def write_summary(run_dir: Path, summary: dict[str, Any]) -> None:
    """summary.json, written atomically so a reader never sees half of it."""
    tmp = run_dir / "summary.json.tmp"
    tmp.write_text(json.dumps(summary, indent=2) + "\n")
    tmp.replace(run_dir / "summary.json")


def count_line(s: dict[str, Any]) -> str:
    """What the run asked for and what became of it, adding up to ``planned``, e.g.
    ``105 planned: 101 measured (101 valid), 4 unplaced (no room on film); 35 films``."""
    touched = f"{s['measurements']} measured ({s['valid']} valid"
    if s.get("flagged_contacts"):
        touched += f", {s['flagged_contacts']} flagged"
    parts = [touched + ")"]
    for key, label in (("skipped", "skipped"), ("unplaced", "unplaced"),
                       ("pending", "not reached")):
        if s.get(key):
            why = _top_reason(s.get("reasons", {}), key)
            parts.append(f"{s[key]} {label}" + (f" ({why})" if why else ""))
    films = f"; {s['films']} films" + (f", {s['flagged_films']} flagged"
                                        if s.get("flagged_films") else "")
    return f"{s['planned']} planned: " + ", ".join(parts) + films


def _top_reason(reasons: dict[str, int], status: str) -> str:
    """The commonest reason for ``status`` (``"status: why"`` keys), with how many others."""
    mine = sorted(((n, key[len(status):].lstrip(": ")) for key, n in reasons.items()
                   if key.startswith(status)), key=lambda nk: (-nk[0], nk[1]))
    if not mine:
        return ""
    return mine[0][1] + (f"; +{len(mine) - 1} more" if len(mine) > 1 else "")


def print_result(run_dir: Path, outcome: Outcome) -> None:
    s = outcome.summary
    print(f"run: {run_dir} ({s['state']})")
    print(count_line(s))
    sim = f", {s['sim_s']:.1f} s simulated" if s.get("simulated") else ""
    print(f"time: {s['wall_s']:.1f} s wall{sim}, {s['per_hour']:.0f} measurements per hour")
    if outcome.error:
        print(f"labflow: {outcome.error}", file=sys.stderr)
    if outcome.state is State.STOPPED:
        print(f"labflow: stopped safely; continue with --resume {run_dir}", file=sys.stderr)
