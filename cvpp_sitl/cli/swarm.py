"""``cvpp-sitl swarm N``: N vehicles in one command (one ``run --instance i`` process each)."""

from __future__ import annotations

import argparse

from . import UsageError, finite_float


def add_parser(subparsers) -> None:
    p = subparsers.add_parser(
        "swarm", help="run N vehicles at once (instances 0..N-1, one process each)",
        description="Run N vehicles, each `cvpp-sitl run --instance i` with the run options "
                    "given after N (system ids 1..N, the GCS link shared on UDP 14550, the "
                    "MAVSDK link on 14540+i, homes --spacing metres apart along east).")
    p.add_argument("count", type=_count, metavar="N", help="number of vehicles (1..32)")
    p.add_argument("run_args", nargs=argparse.REMAINDER, metavar="[--spacing M] [run options]",
                   help="--spacing M: distance between neighbouring homes along east [m] "
                        "(default 5); then the options of `cvpp-sitl run` for every vehicle "
                        "(not --instance, --sysid)")
    p.set_defaults(func=run)


def _spacing(rest: list[str]) -> tuple[float, list[str]]:
    """--spacing M out of the options after N (argparse keeps them all as the remainder)."""
    picker = argparse.ArgumentParser(add_help=False)
    picker.add_argument("--spacing", type=finite_float, default=5.0)
    try:
        known, others = picker.parse_known_args(rest)
    except SystemExit:  # argparse's own message went to stderr
        raise UsageError("--spacing needs a number of metres") from None
    return known.spacing, others


def _count(text: str) -> int:
    try:
        n = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"N must be an integer, got {text!r}") from None
    if not 1 <= n <= 32:
        raise argparse.ArgumentTypeError(f"N must be 1..32, got {n}")
    return n


def run(args) -> int:
    from cvpp_sitl.apps.swarm import run_swarm
    from cvpp_sitl.model.frames import PX4_DEFAULT_HOME, parse_home

    from . import build_parser

    rest = list(args.run_args)
    if rest and rest[0] == "--":
        rest = rest[1:]
    spacing, rest = _spacing(rest)
    for forbidden in ("--instance", "--sysid"):
        if any(a == forbidden or a.startswith(forbidden + "=") for a in rest):
            raise UsageError(f"{forbidden} is set per vehicle by swarm; leave it out")
    # check the run options once, before any vehicle starts (argparse reports and exits 2)
    run_args = build_parser(only="run").parse_args(["run", *rest])
    home = parse_home(run_args.home) if run_args.home else PX4_DEFAULT_HOME
    if "--home" in rest:
        i = rest.index("--home")
        rest = rest[:i] + rest[i + 2:]
    rest = [a for a in rest if not a.startswith("--home=")]
    if not 0.0 <= spacing <= 10_000.0:
        raise UsageError(f"--spacing must be 0..10000 m, got {spacing:g}")
    return run_swarm(args.count, home, spacing, rest)
