"""labflow_fourpoint's benchmarks, ``labflow bench measure``, ``campaign``, ``placement``,
``sweep`` and ``stations`` (docs/benchmarks.md), and the code only they and the tests use.

This entry holds each benchmark's name, help and arguments; the timed code imports only when
a benchmark runs: ``measure`` and ``campaign`` (the two tables), ``throughput`` (the paper's
procedure against labflow's under the timing model), ``soak`` (SIGKILL and ``--resume``),
``simrecipe`` (the hand-placed-poses recipe on the simulated lab), ``placement`` (where
contacts really land, ideal bench against realistic, scored against the simulator's truth),
``sweep`` (the paper's full sweep against the adaptive sweep on the same contacts),
``stations`` (a campaign on 1 station and on N sharing one PostgreSQL queue).
"""

from __future__ import annotations

import argparse


class MeasureBench:
    help = ("time per contact: point-by-point vs buffered sweeps, by phase; or a whole "
            "recipe's overhead per contact by phase (simulated lab)")

    def configure(self, parser: argparse.ArgumentParser) -> None:
        parser.add_argument("--contacts", type=int, default=8, help="contacts per mode (2-14)")
        parser.add_argument("--seed", type=int, default=0, help="simulated slide")
        parser.add_argument("--recipe", metavar="FILE",
                            help="instead: run this simulated recipe whole and break its "
                            "overhead per contact down by phase")
        parser.add_argument("--bench", choices=("ideal", "realistic"),
                            help="with --recipe: the simulated lab's bench (default: the "
                            "recipe's)")

    def run(self, args: argparse.Namespace) -> int:
        from labflow_fourpoint.bench.measure import run

        return run(args)


class CampaignBench:
    help = "paper procedure vs labflow's (meas/h, physics vs overhead), campaign wall and memory"

    def configure(self, parser: argparse.ArgumentParser) -> None:
        parser.add_argument("--seed", type=int, default=0, help="simulated slide")
        parser.add_argument("--films", type=int, default=35, help="films measured (1-35)")
        parser.add_argument("--slides", type=int, default=3,
                            help="slides of the campaign recipe to run (0 skips; 29 is all)")
        parser.add_argument("--scale-films", type=int, default=3,
                            help="films for the two-time-scale check")
        parser.add_argument("--glibc-default", type=int, default=1,
                            help="1: also run the campaign under glibc's default malloc "
                            "settings, side by side (0: don't)")
        parser.add_argument("--soak-kills", type=int, default=0,
                            help="SIGKILLs in the long crash soak (0 skips it)")
        parser.add_argument("--soak-films", type=int, default=35, help="films in the soak")

    def run(self, args: argparse.Namespace) -> int:
        from labflow_fourpoint.bench.campaign import run

        return run(args)


class PlacementBench:
    help = "where contacts really land: ideal bench vs realistic, against the simulator's truth"

    def configure(self, parser: argparse.ArgumentParser) -> None:
        parser.add_argument("--slides", type=int, default=2,
                            help="slides of the campaign recipe per bench (1-29)")
        parser.add_argument("--json", metavar="FILE", help="also write both columns here")
        parser.add_argument("--seed", type=int, default=0,
                            help="lab seed: the first slide and the bench's drawn errors")
        parser.add_argument("--recipe", metavar="FILE",
                            help="a simulated recipe to run instead of the campaign recipe")
        parser.add_argument("--bench", choices=("both", "ideal", "realistic"), default="both",
                            help="which bench columns to run")
        parser.add_argument("--keep", metavar="DIR",
                            help="keep each bench's run (its truth in sim-truth/) in DIR/<bench>")
        parser.add_argument("--bench-override", action="append", default=[], metavar="NAME=V",
                            help="fix one bench error on every column (realism's names), "
                                 "e.g. exchange_shift_mm=0; repeatable")

    def run(self, args: argparse.Namespace) -> int:
        from labflow_fourpoint.bench.placement import run

        return run(args)


class SweepBench:
    help = "the paper's full sweep vs the adaptive sweep on the same contacts (simulated lab)"

    def configure(self, parser: argparse.ArgumentParser) -> None:
        parser.add_argument("--films", type=int, default=35, help="films, a contact each (2-35)")
        parser.add_argument("--seed", type=int, default=0, help="simulated slide and bench")
        parser.add_argument("--bench", choices=("realistic", "ideal"), default="realistic",
                            help="the simulated bench's errors")
        parser.add_argument("--nonlinear-share", type=_share, default=0.2,
                            help="share of films with a bent I-V (the simulator's iv section)")
        parser.add_argument("--hysteretic-share", type=_share, default=0.2,
                            help="share of films whose current lags the bias")
        parser.add_argument("--tolerance", type=float, default=0.01,
                            help="the adaptive sweep's G_ph tolerance")
        parser.add_argument("--min-points", type=int, default=8,
                            help="the adaptive sweep's first stage, voltages per curve")
        parser.add_argument("--json", metavar="FILE", help="also write the figures here")

    def run(self, args: argparse.Namespace) -> int:
        from labflow_fourpoint.bench.sweep import run

        return run(args)


class StationsBench:
    help = "a lab's campaign on 1 station and on N (PostgreSQL queue), in simulated time"

    def configure(self, parser: argparse.ArgumentParser) -> None:
        parser.add_argument("--stations", type=int, default=4, help="stations side by side")
        parser.add_argument("--slides", type=int, default=12, help="slides in the campaign")
        parser.add_argument("--rows", type=int, default=1, help="film rows per slide")
        parser.add_argument("--cols", type=int, default=3, help="film columns per slide")
        parser.add_argument("--k", type=int, default=1, help="poses per film")
        parser.add_argument("--time-scale", type=float, default=1e6,
                            help="simulated seconds per wall second")
        parser.add_argument("--db", metavar="URL", help="a PostgreSQL database to use "
                            "(default: a throwaway server, initdb + pg_ctl, as the tests)")
        parser.add_argument("--json", metavar="FILE", help="also write both columns here")

    def run(self, args: argparse.Namespace) -> int:
        from labflow_fourpoint.bench.stations import run

        return run(args)


def _share(text: str) -> float:
    value = float(text)
    if not 0 <= value <= 1:
        raise argparse.ArgumentTypeError(f"a share is between 0 and 1, not {text}")
    return value


def benchmarks() -> dict[str, MeasureBench | CampaignBench | PlacementBench | SweepBench
                         | StationsBench]:
    """Name -> benchmark, for ``labflow_register_benchmarks``."""
    return {"measure": MeasureBench(), "campaign": CampaignBench(),
            "placement": PlacementBench(), "sweep": SweepBench(), "stations": StationsBench()}
