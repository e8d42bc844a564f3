"""Command-line front end: ``cvpp-sitl SUBCOMMAND ...`` (argparse only; logic lives in the library).

Each subcommand lives in its own module here with ``add_parser(subparsers)``, which registers the
parser and sets ``func`` (Namespace -> exit code). Bad user input raises :class:`UsageError` (or
``ValueError`` from the library's validation) and becomes one line on stderr with exit code 2.

May import: every layer but ``testing``; must not hold logic of its own (it parses options and
calls library functions).
"""

from __future__ import annotations

import argparse
import importlib
import math
import sys


class UsageError(Exception):
    """Bad user input: reported as one line on stderr, exit code 2."""


def finite_float(text: str) -> float:
    """argparse type: a finite float (rejects nan, inf)."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not math.isfinite(value):
        raise argparse.ArgumentTypeError(f"expected a finite number, got {text!r}")
    return value


def omega0_arg(text: str) -> float | str:
    """argparse type for ``--omega0``: a finite speed in rad/s, or ``auto``."""
    if text.strip().lower() == "auto":
        return "auto"
    return finite_float(text)


def prop_arg(text: str) -> int:
    """argparse type for ``--stuck-prop``: 1, 2, 3 or 4."""
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"propeller must be 1, 2, 3 or 4, got {text!r}") from None
    if not 1 <= value <= 4:
        raise argparse.ArgumentTypeError(f"propeller must be 1, 2, 3 or 4, got {value}")
    return value


def add_fault_options(p: argparse.ArgumentParser, *, knowledge_default: str | None) -> None:
    """``--fault-kind`` and ``--fault-knowledge`` (run, fly, montecarlo): issue 9."""
    from cvpp_sitl.model.params import FAULT_KINDS

    p.add_argument("--fault-kind", choices=FAULT_KINDS, metavar="|".join(FAULT_KINDS),
                   help="how the --stuck-prop servo fails: jam (frozen where it is), jam-at "
                        "(slews at its rate limit to --stuck-angle and stays; the default with "
                        "an angle), runaway (drives to --stuck-angle, default a hard-over to "
                        "+alpha_sat), intermittent (sticks and frees again, seeded)")
    p.add_argument("--fault-knowledge", choices=("detect", "oracle"),
                   default=knowledge_default,
                   help="detect: the onboard detector has to find the fault (injecting it "
                        "changes only the plant); oracle: the controller is told at once, as "
                        "the paper assumes"
                        + (f" (default {knowledge_default})" if knowledge_default else
                           " (default: parameter FDI_MODE, detect)"))


def fault_spec(args, *, from_start: bool):
    """The FaultSpec of --stuck-prop/--stuck-angle/--fault-kind, or None; UsageError if they do
    not go together."""
    from cvpp_sitl.model.params import FaultSpec

    kind = getattr(args, "fault_kind", None)
    if args.stuck_prop is None:
        if args.stuck_angle is not None or kind is not None:
            raise UsageError("--stuck-angle and --fault-kind need --stuck-prop (which "
                             "propeller fails)")
        return None
    if kind is None and args.stuck_angle is None and from_start:
        raise UsageError("--stuck-prop needs --stuck-angle (or a --fault-kind: jam, runaway, "
                         "intermittent)")
    if kind in ("jam", "intermittent") and args.stuck_angle is not None:
        raise UsageError(f"a {kind} fault freezes the servo where it is: leave out "
                         f"--stuck-angle")
    return FaultSpec(args.stuck_prop, args.stuck_angle, kind)


class _Parser(argparse.ArgumentParser):
    """argparse with exit code 2 and a one-line message (argparse's default prints usage too)."""

    def error(self, message: str) -> None:  # noqa: D401 - argparse API
        self.exit(2, f"{self.prog}: error: {message}\n")


# Subcommand modules, in the order `--help` lists them.
SUBCOMMANDS = ("run", "swarm", "replay", "fly", "analyze", "design", "montecarlo", "campaign",
               "log", "params", "bench",
               "kernels")  # issue 14: the kernels built ahead of time


def build_parser(only: str | None = None) -> argparse.ArgumentParser:
    """The full parser, or (``only``) one with just that subcommand, which imports only its
    module: ``cvpp-sitl run`` then starts without loading what the other subcommands need."""
    from cvpp_sitl import __version__

    parser = _Parser(prog="cvpp-sitl", description=__doc__.splitlines()[0])
    parser.add_argument("--version", action="version", version=f"cvpp-sitl {__version__}")
    sub = parser.add_subparsers(dest="command", required=True, parser_class=_Parser)
    for name in SUBCOMMANDS if only is None else (only,):
        importlib.import_module(f"{__name__}.{name}").add_parser(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    parser = build_parser(only=argv[0] if argv and argv[0] in SUBCOMMANDS else None)
    args = parser.parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except (UsageError, ValueError) as exc:
        print(f"cvpp-sitl {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130
    except BrokenPipeError:  # `cvpp-sitl analyze | head`: the reader left, nothing to report
        sys.stderr.close()
        return 0

