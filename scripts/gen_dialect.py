#!/usr/bin/env python3
"""Regenerate cvpp_sitl/link/_mavlink_cvpp.py from mavlink/cvpp.xml with pymavlink's mavgen.

The dialect XML includes ``common.xml``; mavgen resolves includes next to the including file, so
the XML is copied into a temporary folder beside pymavlink's own copies of common.xml,
standard.xml and minimal.xml (the installed pymavlink's message set is the reference). The output
is MAVLink 2, Python 3, validated against mavgen's schema. Usage::

    python scripts/gen_dialect.py            # rewrite the committed module
    python scripts/gen_dialect.py --check    # exit 1 if the committed module is out of date
"""

from __future__ import annotations

import argparse
import contextlib
import io
import shutil
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
DIALECT_XML = ROOT / "mavlink" / "cvpp.xml"
MODULE_PATH = ROOT / "cvpp_sitl" / "link" / "_mavlink_cvpp.py"
# The files cvpp.xml pulls in, directly or through common.xml.
INCLUDED_XML = ("common.xml", "standard.xml", "minimal.xml")


def pymavlink_xml_dir() -> Path:
    """Folder of the MAVLink 2 message definitions shipped with the installed pymavlink."""
    import pymavlink.dialects.v20 as v20

    return Path(v20.__file__).resolve().parent


def generate(output: Path, xml: Path = DIALECT_XML) -> None:
    """Run mavgen on ``xml`` and write the Python module to ``output`` (a .py path)."""
    from pymavlink.generator import mavgen, mavparse

    output = Path(output)
    with tempfile.TemporaryDirectory() as tmp:
        tmp_dir = Path(tmp)
        src = pymavlink_xml_dir()
        for name in INCLUDED_XML:
            shutil.copyfile(src / name, tmp_dir / name)
        xml_copy = tmp_dir / xml.name
        shutil.copyfile(xml, xml_copy)
        opts = mavgen.Opts(
            str(tmp_dir / output.stem),
            wire_protocol=mavparse.PROTOCOL_2_0,
            language="Python3",
            validate=True,
        )
        log = io.StringIO()
        with contextlib.redirect_stdout(log):
            ok = mavgen.mavgen(opts, [str(xml_copy)])
        generated = tmp_dir / (output.stem + ".py")
        if not ok or not generated.exists():
            raise RuntimeError(f"mavgen failed on {xml}:\n{log.getvalue()}")
        output.parent.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(generated, output)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--check", action="store_true", help="only compare, do not write")
    parser.add_argument("--output", type=Path, default=MODULE_PATH, help="module to write")
    args = parser.parse_args(argv)
    if not args.check:
        generate(args.output)
        print(f"wrote {args.output}")
        return 0
    with tempfile.TemporaryDirectory() as tmp:
        fresh = Path(tmp) / MODULE_PATH.name
        generate(fresh)
        if fresh.read_bytes() != args.output.read_bytes():
            print(f"{args.output} is out of date: run scripts/gen_dialect.py", file=sys.stderr)
            return 1
    print(f"{args.output} is up to date")
    return 0


if __name__ == "__main__":
    sys.exit(main())
