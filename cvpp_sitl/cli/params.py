"""``cvpp-sitl params``: every parameter's metadata, for ground stations and for reading."""

from __future__ import annotations

import sys
from pathlib import Path


def add_parser(subparsers) -> None:
    p = subparsers.add_parser(
        "params", help="print the parameter metadata (apm.pdef.xml for MAVProxy, JSON, Markdown)",
        description="Write the metadata of every parameter (type, default, range, unit, meaning, "
                    "value and bit labels): 'pdef' is ArduPilot's apm.pdef.xml, which MAVProxy "
                    "reads after `param set_xml_filepath FILE`; 'json' the component-metadata "
                    "file QGroundControl and MAVSDK download from the vehicle; 'markdown' a "
                    "table.")
    p.add_argument("--format", choices=("pdef", "json", "markdown"), default="markdown",
                   help="output format (default markdown)")
    p.add_argument("--out", metavar="FILE", help="write to FILE instead of standard output")
    p.set_defaults(func=run)


def run(args) -> int:
    from cvpp_sitl.autopilot.paramstore import PARAM_TABLE
    from cvpp_sitl.link import param_metadata as pm

    from . import UsageError

    if args.format == "pdef":
        text = pm.pdef_xml(PARAM_TABLE)
    elif args.format == "json":
        text = pm.parameter_json(PARAM_TABLE).decode() + "\n"
    else:
        text = pm.markdown_table(PARAM_TABLE)
    if args.out is None:
        sys.stdout.write(text)
        return 0
    try:
        Path(args.out).write_text(text, encoding="utf-8")
    except OSError as err:
        raise UsageError(f"cannot write {args.out}: {err.strerror or err}") from None
    return 0
