"""Parameter metadata for ground stations, rendered from the parameter table.

The table (:data:`cvpp_sitl.autopilot.paramstore.PARAM_TABLE`) is the one source: each entry's
type, default, range, unit, description, reboot flag, value labels and bitmask labels. Two
formats come out of it:

- **component metadata** (MAVLink's component information protocol, what QGroundControl and
  MAVSDK read at connect): :func:`parameter_json` in the schema of MAVLink's
  ``parameter.schema.json`` (``{"version": 1, "parameters": [{name, type, shortDesc, longDesc,
  units, default, min, max, decimalPlaces, rebootRequired, group, category, values, bitmask}]}``)
  and :func:`general_json`, the general metadata file that points to it (``metadataTypes``
  with the parameter file's MAVLink-FTP URI and CRC). The vehicle serves both over MAVLink FTP
  (:mod:`.ftp_service`) and names the general one in COMPONENT_METADATA. With it QGroundControl
  uses these units and ranges instead of its bundled ArduCopter metadata, which has no entry
  for this vehicle's own parameters;
- **ArduPilot's apm.pdef.xml** (what MAVProxy's ``param help`` and Mission Planner read):
  :func:`pdef_xml`; ``cvpp-sitl params --format pdef`` writes it, MAVProxy reads it after
  ``param set_xml_filepath FILE``.

Pure: text in, text out.
"""

from __future__ import annotations

import json
import math
import zlib
from collections.abc import Iterable
from xml.sax.saxutils import escape, quoteattr

from cvpp_sitl.autopilot.paramstore import ParamDef, ParamType

__all__ = ["parameter_json", "general_json", "pdef_xml", "markdown_table", "METADATA_DIR",
           "GENERAL_PATH", "PARAMETER_PATH", "metadata_files", "COMP_METADATA_TYPE_PARAMETER"]

METADATA_DIR = "@CVPP"
GENERAL_PATH = f"{METADATA_DIR}/general.json"
PARAMETER_PATH = f"{METADATA_DIR}/parameter.json"
COMP_METADATA_TYPE_PARAMETER = 1  # MAVLink COMP_METADATA_TYPE
_OWN_PREFIXES = ("SIM_", "VEH_", "CTL_")  # this vehicle's own parameters (not ArduCopter's)


def _short(d: ParamDef) -> str:
    """A display name: the description up to its first clause break, at most 60 characters."""
    text = d.description.removeprefix("Fixed: ")
    for mark in (";", ": ", " (", ", "):
        if mark in text:
            text = text.split(mark, 1)[0]
    return text if len(text) <= 60 else text[:57].rstrip() + "..."


def _decimals(d: ParamDef) -> int:
    """Decimal places QGroundControl shows: two significant digits of the default (or of the
    range when the default is 0), 1..7."""
    if d.type is ParamType.INT32:
        return 0
    v = abs(d.default) or max(abs(d.min), abs(d.max))
    if v == 0.0:
        return 1
    return max(1, min(7, 2 - math.floor(math.log10(v))))


def _number(d: ParamDef, value: float) -> float | int:
    return int(value) if d.type is ParamType.INT32 else float(value)


def _category(d: ParamDef) -> str:
    return "Simulation" if d.name.startswith(_OWN_PREFIXES) else "Standard"


def parameter_entry(d: ParamDef) -> dict:
    """One parameter in the component-metadata schema."""
    entry = {
        "name": d.name,
        "type": "Int32" if d.type is ParamType.INT32 else "Float",
        "shortDesc": _short(d),
        "longDesc": d.full_description(),
        "units": d.unit,
        "default": _number(d, d.default),
        "min": _number(d, d.min),
        "max": _number(d, d.max),
        "decimalPlaces": _decimals(d),
        "rebootRequired": d.reboot_required,
        "group": d.name.split("_", 1)[0],
        "category": _category(d),
    }
    if d.values:
        entry["values"] = [{"value": v, "description": label} for v, label in d.values]
    if d.bitmask:
        entry["bitmask"] = [{"index": b, "description": label} for b, label in d.bitmask]
    return entry


def parameter_json(definitions: Iterable[ParamDef]) -> bytes:
    """The parameter metadata file (compact JSON, UTF-8)."""
    doc = {"version": 1, "parameters": [parameter_entry(d) for d in definitions]}
    return json.dumps(doc, separators=(",", ":"), allow_nan=False).encode()


def general_json(parameter_file: bytes, uri: str = f"mftp://{PARAMETER_PATH}") -> bytes:
    """The general metadata file: where the parameter metadata is, and its CRC-32."""
    doc = {
        "version": 1,
        "metadataTypes": [{"type": COMP_METADATA_TYPE_PARAMETER, "uri": uri,
                           "fileCrc": zlib.crc32(parameter_file)}],
    }
    return json.dumps(doc, separators=(",", ":")).encode()


def metadata_files(definitions: Iterable[ParamDef]) -> dict[str, bytes]:
    """The files the vehicle serves over MAVLink FTP: FTP path -> content."""
    parameters = parameter_json(definitions)
    return {PARAMETER_PATH: parameters, GENERAL_PATH: general_json(parameters)}


def _pdef_param(d: ParamDef, prefix: str) -> str:
    fields = [f'<field name="Range">{d.min:g} {d.max:g}</field>']
    if d.unit:
        fields.append(f"<field name=\"Units\">{escape(d.unit)}</field>")
    if d.reboot_required:
        fields.append('<field name="RebootRequired">True</field>')
    if d.bitmask:
        bits = ",".join(f"{b}:{label}" for b, label in d.bitmask)
        fields.append(f'<field name="Bitmask">{escape(bits)}</field>')
    body = "".join(f"\n        {f}" for f in fields)
    if d.values:
        values = "".join(f'\n          <value code="{v}">{escape(label)}</value>'
                         for v, label in d.values)
        body += f"\n        <values>{values}\n        </values>"
    if d.bitmask:
        bits = "".join(f'\n          <bit code="{b}">{escape(label)}</bit>'
                       for b, label in d.bitmask)
        body += f"\n        <bitmask>{bits}\n        </bitmask>"
    return (f"      <param humanName={quoteattr(_short(d))} name={quoteattr(prefix + d.name)} "
            f"documentation={quoteattr(d.full_description())} user=\"Standard\">{body}\n"
            "      </param>\n")


def pdef_xml(definitions: Iterable[ParamDef]) -> str:
    """ArduPilot's apm.pdef.xml: ArduCopter's parameters under ``vehicles``, this vehicle's own
    (SIM_*, VEH_*, CTL_*) under ``libraries``."""
    defs = list(definitions)
    vehicle = "".join(_pdef_param(d, "ArduCopter:") for d in defs
                      if not d.name.startswith(_OWN_PREFIXES))
    own = "".join(_pdef_param(d, "") for d in defs if d.name.startswith(_OWN_PREFIXES))
    return ('<?xml version="1.0" encoding="utf-8"?>\n<paramfile>\n  <vehicles>\n'
            f'    <parameters name="ArduCopter">\n{vehicle}    </parameters>\n  </vehicles>\n'
            f'  <libraries>\n    <parameters name="CVPP_">\n{own}    </parameters>\n'
            '  </libraries>\n</paramfile>\n')


def markdown_table(definitions: Iterable[ParamDef]) -> str:
    """Every parameter as a Markdown table (name, type, default, range, unit, meaning)."""
    rows = ["| name | type | default | range | unit | meaning |",
            "| --- | --- | --- | --- | --- | --- |"]
    for d in definitions:
        meaning = d.full_description().replace("|", "/")
        if d.values:
            meaning += " (" + ", ".join(f"{v} {label}" for v, label in d.values) + ")"
        if d.bitmask:
            meaning += " (bits: " + ", ".join(f"{b} {label}" for b, label in d.bitmask) + ")"
        rng = f"{d.min:g}" if d.fixed else f"{d.min:g} .. {d.max:g}"
        rows.append(f"| `{d.name}` | {d.type.name} | {d.default:g} | {rng} | {d.unit} | "
                    f"{meaning} |")
    return "\n".join(rows) + "\n"
