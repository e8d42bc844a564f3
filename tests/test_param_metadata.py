"""Parameter metadata for ground stations, and the read-only MAVLink FTP that serves it.

The component metadata (general.json -> parameter.json) named by COMPONENT_METADATA and
downloaded over MAVLink FTP, read back by MAVSDK's component-metadata plugin (which follows the
same steps as QGroundControl's ComponentInformationManager) and by pymavlink's MAVFTP client;
ArduPilot's apm.pdef.xml read by MAVProxy's parameter help.
"""

import json
import struct
import time
import zlib

import pytest

from cvpp_sitl.autopilot.paramstore import PARAM_TABLE, ParamStore, ParamType
from cvpp_sitl.link import param_metadata as pm
from cvpp_sitl.link.dialect import mavlink as mav
from cvpp_sitl.link.endpoint import MavlinkEndpoint
from cvpp_sitl.link.ftp_service import FtpError, FtpOp
from cvpp_sitl.testing import sitl
from cvpp_sitl.testing.fake_gcs import FakeGcs

DEFS = {d.name: d for d in PARAM_TABLE}


def test_every_parameter_has_metadata_in_the_component_metadata_schema():
    doc = json.loads(pm.parameter_json(PARAM_TABLE))
    assert doc["version"] == 1 and [p["name"] for p in doc["parameters"]] == list(DEFS)
    by_name = {p["name"]: p for p in doc["parameters"]}
    for name, p in by_name.items():
        d = DEFS[name]
        assert p["type"] == ("Int32" if d.type is ParamType.INT32 else "Float")
        assert p["min"] <= p["default"] <= p["max"] and p["units"] == d.unit
        assert p["shortDesc"] and p["longDesc"]
    fence = by_name["FENCE_ACTION"]
    assert {"value": 1, "description": "RTL or Land"} in fence["values"]
    assert by_name["FENCE_TYPE"]["bitmask"][1] == {"index": 1, "description": "Circle"}
    assert by_name["FS_OPTIONS"]["bitmask"][3]["description"].startswith("Continue if landing")
    assert by_name["SIM_OMEGA0"]["category"] == "Simulation"
    assert by_name["WPNAV_SPEED"]["units"] == "cm/s" and by_name["VEH_K1"]["decimalPlaces"] == 7
    files = pm.metadata_files(PARAM_TABLE)
    general = json.loads(files[pm.GENERAL_PATH])
    (entry,) = general["metadataTypes"]
    assert entry["type"] == 1 and entry["uri"] == "mftp://@CVPP/parameter.json"
    assert entry["fileCrc"] == zlib.crc32(files[pm.PARAMETER_PATH])


# --- FTP over the in-memory ground station ----------------------------------------------------
def ftp(gcs, seq, opcode, data=b"", session=0, offset=0, size=None):
    size = len(data) if size is None else size
    payload = struct.pack("<HBBBBBxI", seq, session, opcode, size, 0, 0, offset) + data
    gcs.send(mav.MAVLink_file_transfer_protocol_message(0, 1, 1, list(payload.ljust(251, b"\0"))))
    out = []
    for m in gcs.take("FILE_TRANSFER_PROTOCOL"):
        raw = bytes(m.payload)
        seq_r, sess, op, n, req, burst, off = struct.unpack_from("<HBBBBBxI", raw)
        out.append((seq_r, sess, op, req, burst, off, raw[12:12 + n]))
    return out


def make():
    ep = MavlinkEndpoint(ParamStore())
    gcs = FakeGcs(ep)
    gcs.poll()
    gcs.clear()
    return ep, gcs


def test_ftp_open_burst_read_eof_terminate():
    ep, gcs = make()
    content = ep.ftp.files[pm.PARAMETER_PATH]
    ((seq, session, op, req, _, _, data),) = ftp(gcs, 1, FtpOp.OPEN_RO, b"/@CVPP/parameter.json")
    assert (seq, op, req) == (2, FtpOp.ACK, FtpOp.OPEN_RO)
    assert struct.unpack("<I", data)[0] == len(content)
    got, offset, seq = b"", 0, 3
    while True:
        replies = ftp(gcs, seq, FtpOp.BURST_READ, session=session, offset=offset, size=239)
        if replies[-1][2] == FtpOp.NAK:
            assert replies == [(seq + 1, session, FtpOp.NAK, FtpOp.BURST_READ, 0, offset,
                                bytes([FtpError.EOF]))]
            break
        assert [r[0] for r in replies] == list(range(seq + 1, seq + 1 + len(replies)))
        assert replies[-1][4] == 1 and not any(r[4] for r in replies[:-1])  # burst_complete
        for r in replies:
            assert r[5] == offset + (len(got) - offset) or r[5] == len(got)
            got += r[6]
        offset, seq = len(got), replies[-1][0] + 1
    assert got == content
    ((_, _, op, _, _, _, data),) = ftp(gcs, seq, FtpOp.READ, session=session, offset=10, size=5)
    assert op == FtpOp.ACK and data == content[10:15]
    assert ftp(gcs, seq + 2, FtpOp.TERMINATE, session=session)[0][2] == FtpOp.ACK
    ((_, _, op, _, _, _, data),) = ftp(gcs, seq + 4, FtpOp.READ, session=session, size=5)
    assert op == FtpOp.NAK and data == bytes([FtpError.INVALID_SESSION])


def test_ftp_list_crc_and_refusals():
    ep, gcs = make()
    ((_, _, op, _, _, _, data),) = ftp(gcs, 1, FtpOp.LIST, b"@CVPP")
    sizes = {n: len(ep.ftp.files[f"@CVPP/{n}"]) for n in ("general.json", "parameter.json")}
    assert op == FtpOp.ACK and data.split(b"\0")[:2] == [
        f"F{n}\t{s}".encode() for n, s in sorted(sizes.items())]
    assert ftp(gcs, 3, FtpOp.LIST, b"@CVPP", offset=2)[0][6] == bytes([FtpError.EOF])
    assert ftp(gcs, 5, FtpOp.LIST, b"/")[0][6] == b"D@CVPP\0"
    ((_, _, op, _, _, _, data),) = ftp(gcs, 7, FtpOp.CRC32, b"@CVPP/general.json")
    assert struct.unpack("<I", data)[0] == zlib.crc32(ep.ftp.files[pm.GENERAL_PATH])
    for opcode, path, error in ((FtpOp.OPEN_RO, b"@PARAM/param.pck?withdefaults=1",
                                 FtpError.FILE_NOT_FOUND),
                                (FtpOp.CREATE, b"@CVPP/x", FtpError.FILE_PROTECTED),
                                (FtpOp.REMOVE, b"@CVPP/general.json", FtpError.FILE_PROTECTED),
                                (99, b"", FtpError.UNKNOWN_COMMAND)):
        ((_, _, op, _, _, _, data),) = ftp(gcs, 9, opcode, path)
        assert op == FtpOp.NAK and data == bytes([error])


def test_component_metadata_names_the_general_file():
    ep, gcs = make()
    gcs.command_long(mav.MAV_CMD_REQUEST_MESSAGE, mav.MAVLINK_MSG_ID_COMPONENT_METADATA)
    assert gcs.acks()[0].result == 0
    (cm,) = gcs.take("COMPONENT_METADATA")
    assert cm.uri == "mftp://@CVPP/general.json"
    assert cm.file_crc == zlib.crc32(ep.ftp.files[pm.GENERAL_PATH])


# --- real clients -----------------------------------------------------------------------------
@pytest.mark.e2e
def test_mavsdk_component_metadata_and_pymavlink_ftp_read_the_metadata():
    mavsdk = pytest.importorskip("mavsdk")
    from mavsdk.plugins.component_metadata import (
        ComponentMetadata,
        ComponentMetadataError,
        MetadataType,
    )
    from pymavlink import mavutil
    from pymavlink.mavftp import MAVFTP

    with sitl(speedup=1) as vehicle:
        served = vehicle.runtime.endpoint.ftp.files[pm.PARAMETER_PATH]
        m = mavsdk.Mavsdk(mavsdk.Configuration.create_with_component_type(
            mavsdk.ComponentType.GROUND_STATION))
        try:
            m.add_any_connection(vehicle.mavsdk_url)
            system = m.first_autopilot(30)
            metadata = ComponentMetadata(system)
            metadata.request_autopilot_component()
            deadline, got = time.monotonic() + 30, None
            while got is None and time.monotonic() < deadline:
                try:
                    got = metadata.get_metadata(1, MetadataType.PARAMETER).json_metadata
                except ComponentMetadataError:
                    time.sleep(0.2)
        finally:
            m.destroy()
        assert got is not None, "MAVSDK got no parameter metadata"
        assert json.loads(got) == json.loads(served)
        gcs = mavutil.mavlink_connection(vehicle.connection, source_system=255,
                                         source_component=190)
        gcs.mav.heartbeat_send(6, 8, 0, 0, 0)
        gcs.wait_heartbeat(timeout=10)
        client = MAVFTP(gcs, 1, 1)
        assert client.read(pm.PARAMETER_PATH, len(served)) == served
        listing = client.cmd_list(["@CVPP"]).directory_listing
        assert {e.name for e in listing} == {"general.json", "parameter.json"}


def test_mavproxy_reads_the_pdef_xml(tmp_path):
    from MAVProxy.modules.lib.param_help import ParamHelp

    path = tmp_path / "cvpp.pdef.xml"
    path.write_text(pm.pdef_xml(PARAM_TABLE))
    helper = ParamHelp()
    helper.param_use_xml_filepath(str(path))
    tree = helper.param_help_tree()
    assert set(tree) == set(DEFS)
    assert tree["FENCE_ALT_MAX"].get("humanName") == "Maximum altitude above home"
    assert str(helper.param_info("FENCE_ACTION", 2)) == "Always Land"
    assert helper.param_info("FENCE_TYPE", 3) == "Max altitude|Circle"
    assert "rad/s" in {str(f) for f in tree["SIM_OMEGA0"].field}
