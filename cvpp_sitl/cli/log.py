"""``cvpp-sitl log info|plot|export|recover``: inspect and repair flight logs (argparse only).

The work is done by :mod:`cvpp_sitl.logs.logtools`; a missing, empty or non-MCAP file is one line on
stderr and exit code 2.
"""

from __future__ import annotations

import argparse
import json
import sys

from cvpp_sitl.logs import logtools


def add_parser(subparsers: argparse._SubParsersAction) -> argparse.ArgumentParser:
    """Register ``log`` and its sub-subcommands on ``subparsers``; returns the ``log`` parser."""
    parser = subparsers.add_parser(
        "log",
        help="inspect, export, plot and recover MCAP flight logs",
        description="Inspect, export, plot and recover MCAP flight logs.",
    )
    parser.set_defaults(func=_no_action, log_parser=parser)
    sub = parser.add_subparsers(dest="log_command", metavar="{info,plot,export,recover}")

    info = sub.add_parser("info", help="summary: duration, topics and rates, faults, tracking")
    info.add_argument("log", metavar="LOG", help="MCAP file")
    info.add_argument("--json", action="store_true", help="print one JSON object")
    info.set_defaults(func=cmd_info)

    plot = sub.add_parser("plot", help="tracking, attitude, yaw rate vs r*, pitch, omega0")
    plot.add_argument("log", metavar="LOG", help="MCAP file")
    plot.add_argument("--out", required=True, metavar="PNG", help="output image")
    plot.set_defaults(func=cmd_plot)

    export = sub.add_parser("export", help="one CSV file per topic")
    export.add_argument("log", metavar="LOG", help="MCAP file")
    export.add_argument("--out", required=True, metavar="DIR", help="output folder (created)")
    export.set_defaults(func=cmd_export)

    recover = sub.add_parser("recover", help="rewrite a file a killed run left incomplete")
    recover.add_argument("log", metavar="IN", help="incomplete MCAP file")
    recover.add_argument(
        "--out", metavar="OUT", help="output file (default: IN with .recovered.mcap)"
    )
    recover.set_defaults(func=cmd_recover)
    return parser


def _error(args: argparse.Namespace, exc: Exception) -> int:
    print(f"cvpp-sitl log {args.log_command}: error: {exc}", file=sys.stderr)
    return 2


def _no_action(args: argparse.Namespace) -> int:
    args.log_parser.print_usage(sys.stderr)
    print("cvpp-sitl log: error: choose one of info, plot, export, recover", file=sys.stderr)
    return 2


def cmd_info(args: argparse.Namespace) -> int:
    try:
        info = logtools.summarize(args.log)
    except logtools.LogError as exc:
        return _error(args, exc)
    if args.json:
        print(json.dumps(info, default=str))
    else:
        print(logtools.format_info(info))
    if info["needs_recovery"]:
        print(
            f"cvpp-sitl log info: {args.log} needs recovery: run cvpp-sitl log recover {args.log}",
            file=sys.stderr,
        )
    return 0


def cmd_plot(args: argparse.Namespace) -> int:
    try:
        out = logtools.plot_log(args.log, args.out)
    except logtools.LogError as exc:
        return _error(args, exc)
    print(f"wrote {out}")
    return 0


def cmd_export(args: argparse.Namespace) -> int:
    try:
        files = logtools.export_csv(args.log, args.out)
    except logtools.LogError as exc:
        return _error(args, exc)
    print(f"wrote {len(files)} CSV files to {args.out}")
    return 0


def cmd_recover(args: argparse.Namespace) -> int:
    try:
        result = logtools.recover(args.log, args.out)
    except logtools.LogError as exc:
        return _error(args, exc)
    if not result.written:
        print(f"{args.log} is already complete; nothing to recover")
        return 0
    print(
        f"recovered {result.message_count:,} messages up to {result.end_us * 1e-6:.3f} s "
        f"simulated time into {result.out_path} (dropped {result.dropped_bytes:,} bytes: "
        f"{result.problem})"
    )
    return 0
