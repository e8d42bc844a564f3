"""QGroundControl's connect sequence for an ArduPilot vehicle, replayed; then its panels' params.

What QGroundControl (4.4 to 5.1) does when an ArduCopter appears, step by step, as its sources
do it (docs/ground-stations.md has the references): the stream requests of APMFirmwarePlugin,
AUTOPILOT_VERSION, AVAILABLE_MODES, the component metadata (COMPONENT_METADATA, then the files
over MAVLink FTP), the parameter file over FTP (``@PARAM/param.pck``, refused, so it falls
back), the full parameter download with its gap filling, SYSTEM_TIME, the mission, the fence
and the rally points (loaded only with the MISSION_FENCE / MISSION_RALLY capabilities), and the
gimbal probe. No step may fail and none may make the vehicle send a WARNING (or worse)
STATUSTEXT, which QGroundControl shows the pilot. Then every parameter its ArduPilot panels and
indicators read must exist (:data:`PANEL_PARAMS`, by the QGroundControl file that reads it),
else QGroundControl reports "Parameters are missing from firmware".

The vehicle already holds a mission, a fence and rally points (uploaded by another ground
station first, as a field would have them).
"""

from __future__ import annotations

import json
import math
import struct
import threading
import time

import pytest
from pymavlink import mavutil

from cvpp_sitl.autopilot.mission import load_mission
from cvpp_sitl.link.dialect import mavlink as dialect
from cvpp_sitl.link.ftp_service import FtpError, FtpOp
from cvpp_sitl.model import frames
from cvpp_sitl.testing import sitl

pytestmark = pytest.mark.e2e
mavlink = mavutil.mavlink

#: The parameters QGroundControl's ArduCopter panels read unconditionally, by the file that reads
#: them (src/FirmwarePlugin/APM and src/AutoPilotPlugins/APM of QGroundControl).
PANEL_PARAMS: dict[str, tuple[str, ...]] = {
    "APMBatteryIndicator.qml": ("BATT_MONITOR", "BATT_FS_LOW_ACT", "BATT_LOW_VOLT",
                                "BATT_LOW_MAH", "BATT_FS_CRT_ACT", "BATT_CRT_VOLT",
                                "BATT_CRT_MAH"),
    "APMMainStatusIndicatorContentItem.qml": ("FS_GCS_ENABLE", "FS_GCS_TIMEOUT", "FS_OPTIONS"),
    "APMFlightModeIndicator.qml": ("FLTMODE1", "FLTMODE2", "FLTMODE3", "FLTMODE4", "FLTMODE5",
                                   "FLTMODE6", "FLTMODE_CH", "RTL_ALT"),
    "APMFirmwarePlugin.cc (Fly view)": ("PILOT_TKOFF_ALT", "WPNAV_SPEED", "RTL_ALT",
                                        "ATC_RATE_Y_MAX", "WP_YAW_BEHAVIOR"),
    "APMAirframeComponent": ("FRAME_CLASS", "FRAME_TYPE"),
    "APMSensorParams.qml": ("COMPASS_DEV_ID", "COMPASS_DEV_ID2", "COMPASS_DEV_ID3",
                            "COMPASS_OFS_X", "COMPASS_OFS_Y", "COMPASS_OFS_Z", "COMPASS_OFS2_X",
                            "COMPASS_OFS2_Y", "COMPASS_OFS2_Z", "COMPASS_OFS3_X",
                            "COMPASS_OFS3_Y", "COMPASS_OFS3_Z", "COMPASS_DEC",
                            "COMPASS_PRIO1_ID", "COMPASS_PRIO2_ID", "COMPASS_PRIO3_ID",
                            "COMPASS_USE", "COMPASS_USE2", "COMPASS_USE3", "COMPASS_EXTERNAL",
                            "COMPASS_ORIENT", "INS_ACC_ID"),
    "APMSensorsComponent": ("INS_ACCOFFS_X", "INS_ACCOFFS_Y", "INS_ACCOFFS_Z",
                            "AHRS_ORIENTATION"),
    "APMPowerComponent.qml": ("BATT_MONITOR", "BATT_CAPACITY", "BATT_ARM_VOLT",
                              "BATT_AMP_PERVLT", "BATT_AMP_OFFSET", "BATT_VOLT_MULT",
                              "BATT_VOLT_PIN", "BATT_CURR_PIN"),
    "APMSafetyComponentCopter.qml": ("FS_GCS_ENABLE", "FS_THR_ENABLE", "FS_THR_VALUE",
                                     "BATT_FS_LOW_ACT", "BATT_LOW_MAH", "BATT_LOW_VOLT",
                                     "BATT_FS_CRT_ACT", "FENCE_ACTION", "FENCE_ALT_MAX",
                                     "FENCE_ENABLE", "FENCE_MARGIN", "FENCE_RADIUS",
                                     "FENCE_TYPE", "LAND_SPEED", "RTL_ALT", "RTL_LOIT_TIME",
                                     "RTL_ALT_FINAL", "ARMING_CHECK"),
    "APMTuningComponentCopter.qml": ("ATC_RAT_RLL_P", "ATC_RAT_RLL_I", "ATC_RAT_PIT_P",
                                     "ATC_RAT_PIT_I", "PSC_ACCZ_P", "PSC_ACCZ_I", "MOT_SPIN_ARM",
                                     "MOT_SPIN_MIN", "AUTOTUNE_AXES", "ATC_INPUT_TC",
                                     "RC7_OPTION", "RC8_OPTION", "RC9_OPTION", "RC10_OPTION",
                                     "RC11_OPTION", "RC12_OPTION"),
    "APMRadioComponent": ("RCMAP_ROLL", "RCMAP_PITCH", "RCMAP_YAW", "RCMAP_THROTTLE",
                          *(f"RC{n}_{k}" for n in range(1, 5) for k in ("MIN", "MAX", "TRIM"))),
    "APMFlightModesComponent": ("FLTMODE1", "FLTMODE6", "FLTMODE_CH", "SIMPLE", "SUPER_SIMPLE"),
}
#: Pilot input, flight modes and RC: issue 12's (SIMPLE, SUPER_SIMPLE, FLTMODE*, RC* have their
#: effect; RCn_OPTION is fixed at 0, no auxiliary functions).
PILOT_INPUT_PARAMS = frozenset({
    *(f"FLTMODE{n}" for n in range(1, 7)), "FLTMODE_CH", "SIMPLE", "SUPER_SIMPLE",
    "FS_THR_ENABLE", "FS_THR_VALUE", "WP_YAW_BEHAVIOR", "RCMAP_ROLL", "RCMAP_PITCH",
    "RCMAP_YAW", "RCMAP_THROTTLE", *(f"RC{n}_{k}" for n in range(1, 5) for k in ("MIN", "MAX",
                                                                                  "TRIM")),
    *(f"RC{n}_OPTION" for n in range(7, 13)),
})
_FTP_CHUNK = 239


class Qgc:
    """A ground station that reads everything on a thread and answers like QGroundControl."""

    def __init__(self, url: str) -> None:
        self.conn = mavutil.mavlink_connection(url, source_system=255, source_component=190)
        # QGroundControl's MAVLink knows COMPONENT_METADATA (397); pymavlink's ardupilotmega
        # does not: speak the vehicle's dialect (common.xml plus it)
        self.conn.mav = dialect.MAVLink(self.conn, srcSystem=255, srcComponent=190)
        self.conn.mav.robust_parsing = True
        self.inbox: list = []
        self.lock = threading.Lock()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._read, daemon=True)
        self._thread.start()

    def _read(self) -> None:
        while not self._stop.is_set():
            msg = self.conn.recv_match(blocking=True, timeout=0.1)
            if msg is not None and msg.get_type() != "BAD_DATA":
                with self.lock:
                    self.inbox.append(msg)

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=2)
        self.conn.close()

    def send(self, msg) -> None:
        self.conn.mav.send(msg)

    def heartbeat(self) -> None:
        self.conn.mav.heartbeat_send(mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID, 0, 0,
                                     mavlink.MAV_STATE_ACTIVE)

    def take(self, kind: str, cond=lambda m: True, timeout_s: float = 5.0, keep: bool = False):
        """The first message of ``kind`` meeting ``cond`` (removed from the inbox)."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            with self.lock:
                for i, m in enumerate(self.inbox):
                    if m.get_type() == kind and cond(m):
                        return m if keep else self.inbox.pop(i)
            time.sleep(0.005)
        return None

    def all(self, kind: str) -> list:
        with self.lock:
            return [m for m in self.inbox if m.get_type() == kind]

    def command(self, command: int, *params: float, component: int = 1):
        """COMMAND_LONG as QGroundControl's requestMessage / sendMavCommand, with retries."""
        p = list(params) + [0.0] * (7 - len(params))
        for confirmation in range(3):
            self.conn.mav.command_long_send(1, component, command, confirmation, *p)
            ack = self.take("COMMAND_ACK", lambda m: m.command == command, timeout_s=3.0)
            if ack is not None:
                return ack
        raise AssertionError(f"no COMMAND_ACK for command {command}")

    # --- MAVLink FTP as QGroundControl's FTPManager downloads a file -------------------------
    def ftp(self, seq, opcode, data=b"", session=0, offset=0, size=None):
        size = len(data) if size is None else size
        payload = struct.pack("<HBBBBBxI", seq, session, opcode, size, 0, 0, offset) + data
        self.conn.mav.file_transfer_protocol_send(0, 1, 1, list(payload.ljust(251, b"\0")))

    def ftp_reply(self, seq, timeout_s=3.0):
        m = self.take("FILE_TRANSFER_PROTOCOL",
                      lambda m: (m.payload[0] | m.payload[1] << 8) == seq, timeout_s)
        assert m is not None, f"no FTP reply with seq {seq}"
        raw = bytes(m.payload)
        seq_r, session, op, n, req, burst, offset = struct.unpack_from("<HBBBBBxI", raw)
        return op, req, session, burst, offset, raw[12:12 + n]

    def download(self, path: str) -> bytes | None:
        """OpenFileRO, bursts, ResetSessions (FTPManager::download); None if refused."""
        self.ftp(1, FtpOp.OPEN_RO, path.encode())
        op, req, session, _, _, data = self.ftp_reply(2)
        assert req == FtpOp.OPEN_RO
        if op == FtpOp.NAK:
            return None
        size = struct.unpack("<I", data)[0]
        got, seq = b"", 3
        while True:
            self.ftp(seq, FtpOp.BURST_READ, session=session, offset=len(got), size=_FTP_CHUNK)
            seq += 1
            while True:
                op, req, _, burst, offset, data = self.ftp_reply(seq)
                if op == FtpOp.NAK:
                    assert data == bytes([FtpError.EOF])
                    break
                assert offset == len(got)
                got += data
                if burst:
                    break
                seq += 1
            if op == FtpOp.NAK:
                break
            seq += 1
        self.ftp(seq + 1, FtpOp.RESET)
        assert self.ftp_reply(seq + 2)[0] == FtpOp.ACK
        assert len(got) == size
        return got

    def download_items(self, mission_type: int) -> list:
        self.conn.mav.mission_request_list_send(1, 1, mission_type)
        count = self.take("MISSION_COUNT", lambda m: m.mission_type == mission_type)
        assert count is not None, f"no MISSION_COUNT for mission type {mission_type}"
        items = []
        for seq in range(count.count):
            self.conn.mav.mission_request_int_send(1, 1, seq, mission_type)
            item = self.take("MISSION_ITEM_INT", lambda m, s=seq: m.seq == s
                             and m.mission_type == mission_type)
            assert item is not None, f"mission type {mission_type}: no item {seq}"
            items.append(item)
        self.conn.mav.mission_ack_send(1, 1, mavlink.MAV_MISSION_ACCEPTED, mission_type)
        return items


def _upload(gcs, items, mission_type) -> int:
    gcs.mav.mission_count_send(1, 1, len(items), mission_type)
    while True:
        msg = gcs.recv_match(type=["MISSION_REQUEST_INT", "MISSION_REQUEST", "MISSION_ACK"],
                             blocking=True, timeout=5)
        assert msg is not None
        if msg.get_type() == "MISSION_ACK":
            return msg.type
        gcs.mav.send(items[msg.seq])


def _prepare(vehicle) -> None:
    """Another ground station uploads a mission, a fence (a polygon and a circle) and rally
    points first."""
    gcs = mavutil.mavlink_connection(vehicle.connection, source_system=254, source_component=190)
    gcs.mav.heartbeat_send(6, 8, 0, 0, 0)
    assert gcs.wait_heartbeat(timeout=10)
    home = frames.PX4_DEFAULT_HOME
    wire = load_mission("missions/square.plan").to_wire_items()
    mission = [gcs.mav.mission_item_int_encode(
        1, 1, it.seq, it.frame, it.command, 0, int(it.autocontinue), it.param1, it.param2,
        it.param3, it.param4, round(it.x * 1e7), round(it.y * 1e7), it.z, 0) for it in wire]
    assert _upload(gcs, mission, 0) == mavlink.MAV_MISSION_ACCEPTED

    def ll(e, n):
        lat, lon, _ = frames.enu_to_geodetic(home, (e, n, 0.0))
        return round(lat * 1e7), round(lon * 1e7)

    corners = [(-60, -60), (60, -60), (60, 60), (-60, 60)]
    fence = [gcs.mav.mission_item_int_encode(
        1, 1, i, mavlink.MAV_FRAME_GLOBAL, mavlink.MAV_CMD_NAV_FENCE_POLYGON_VERTEX_INCLUSION, 0,
        1, 4, 0, 0, 0, *ll(e, n), 0.0, 1) for i, (e, n) in enumerate(corners)]
    fence.append(gcs.mav.mission_item_int_encode(
        1, 1, 4, mavlink.MAV_FRAME_GLOBAL, mavlink.MAV_CMD_NAV_FENCE_CIRCLE_EXCLUSION, 0, 1, 5.0,
        0, 0, 0, *ll(30, 0), 0.0, 1))
    assert _upload(gcs, fence, 1) == mavlink.MAV_MISSION_ACCEPTED
    rally = [gcs.mav.mission_item_int_encode(
        1, 1, 0, mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, mavlink.MAV_CMD_NAV_RALLY_POINT, 0, 1,
        0, 0, 0, 0, *ll(20, 20), 10.0, 2)]
    assert _upload(gcs, rally, 2) == mavlink.MAV_MISSION_ACCEPTED
    gcs.close()


def connect_like_qgroundcontrol(vehicle) -> dict:
    """The connect sequence; returns what QGroundControl would hold afterwards."""
    q = Qgc(vehicle.connection)
    out: dict = {}
    try:
        deadline = time.monotonic() + 10
        while q.take("HEARTBEAT", lambda m: m.get_srcComponent() == 1, 0.5) is None:
            q.heartbeat()
            assert time.monotonic() < deadline, "no HEARTBEAT from component 1"
        # 1. streams (APMFirmwarePlugin::initializeStreamRates), then two message intervals
        for stream, rate in ((mavlink.MAV_DATA_STREAM_RAW_SENSORS, 2),
                             (mavlink.MAV_DATA_STREAM_EXTENDED_STATUS, 2),
                             (mavlink.MAV_DATA_STREAM_RC_CHANNELS, 2),
                             (mavlink.MAV_DATA_STREAM_POSITION, 3),
                             (mavlink.MAV_DATA_STREAM_EXTRA1, 10),
                             (mavlink.MAV_DATA_STREAM_EXTRA2, 10),
                             (mavlink.MAV_DATA_STREAM_EXTRA3, 3)):
            q.conn.mav.request_data_stream_send(1, 1, stream, rate, 1)
        for msg_id in (mavlink.MAVLINK_MSG_ID_HOME_POSITION,
                       mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE):
            assert q.command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, msg_id, 1e6).result == 0
        # 2. AUTOPILOT_VERSION
        assert q.command(mavlink.MAV_CMD_REQUEST_MESSAGE, 148).result == 0
        av = q.take("AUTOPILOT_VERSION")
        out["autopilot_version"] = av
        # 3. standard modes: refused, QGroundControl uses its ArduCopter table
        assert q.command(mavlink.MAV_CMD_REQUEST_MESSAGE, 435, 1).result != 0
        # 4. component metadata, then its files over FTP
        assert q.command(mavlink.MAV_CMD_REQUEST_MESSAGE, 397).result == 0
        cm = q.take("COMPONENT_METADATA")
        assert cm is not None and cm.uri.startswith("mftp://")
        general = json.loads(q.download(cm.uri[len("mftp:/"):]))  # FTPManager keeps the "/"
        (ptype,) = [t for t in general["metadataTypes"] if t["type"] == 1]
        out["parameter_metadata"] = json.loads(q.download(ptype["uri"][len("mftp:/"):]))
        # 5. parameters: the parameter file over FTP first (refused), then the list
        assert q.download("@PARAM/param.pck?withdefaults=1") is None
        q.conn.mav.param_request_list_send(1, 0)
        params, count, quiet_since = {}, None, time.monotonic()
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline and (count is None or len(params) < count):
            pv = q.take("PARAM_VALUE", timeout_s=0.2)
            if pv is not None:
                assert count in (None, pv.param_count), "the parameter count changed"
                count = pv.param_count
                params[pv.param_index] = pv
                quiet_since = time.monotonic()
            elif count is not None and time.monotonic() - quiet_since > 3.0:
                for index in sorted(set(range(count)) - set(params))[:11]:  # gap filling
                    q.conn.mav.param_request_read_send(1, 1, b"", index)
                quiet_since = time.monotonic()
        assert count is not None and len(params) == count, f"{len(params)} of {count} values"
        out["params"] = {pv.param_id: pv for pv in params.values()}
        # 6. SYSTEM_TIME from the ground station (nothing to answer)
        q.conn.mav.system_time_send(int(time.time() * 1e6), 0)
        # 7. mission, fence, rally (fence and rally only with their capability bits)
        out["mission"] = q.download_items(mavlink.MAV_MISSION_TYPE_MISSION)
        caps = av.capabilities
        assert caps & mavlink.MAV_PROTOCOL_CAPABILITY_MISSION_FENCE
        assert caps & mavlink.MAV_PROTOCOL_CAPABILITY_MISSION_RALLY
        out["fence"] = q.download_items(mavlink.MAV_MISSION_TYPE_FENCE)
        out["rally"] = q.download_items(mavlink.MAV_MISSION_TYPE_RALLY)
        # 8. the gimbal probe (GimbalController)
        assert q.command(mavlink.MAV_CMD_REQUEST_MESSAGE, 280, component=0).result != 0
        time.sleep(0.5)
        out["texts"] = q.all("STATUSTEXT")
        out["streamed"] = {m.get_type() for m in q.inbox}
        out["battery"] = q.take("BATTERY_STATUS", timeout_s=5, keep=True)
        out["system_time"] = q.take("SYSTEM_TIME", timeout_s=5, keep=True)
    finally:
        q.close()
    return out


@pytest.fixture(scope="module")
def connected():
    with sitl(speedup=5) as vehicle:
        _prepare(vehicle)
        yield connect_like_qgroundcontrol(vehicle), vehicle.runtime


def test_connect_sequence_completes_without_a_warning(connected):
    seen, rt = connected
    av = seen["autopilot_version"]
    assert av.flight_sw_version >> 24 == 4 and (av.flight_sw_version >> 16) & 0xFF == 5
    assert av.flight_sw_version & 0xFF == mavlink.FIRMWARE_VERSION_TYPE_DEV  # no "not stable"
    bad = [(t.severity, t.text) for t in seen["texts"]
           if t.severity <= mavlink.MAV_SEVERITY_WARNING]
    assert bad == [], f"QGroundControl would show these to the pilot: {bad}"
    assert len(seen["mission"]) == 8 and seen["mission"][0].seq == 0  # home + the square
    assert [m.command for m in seen["fence"]] == [5001] * 4 + [5004]
    assert [m.command for m in seen["rally"]] == [5100]
    for kind in ("HEARTBEAT", "SYS_STATUS", "GLOBAL_POSITION_INT", "ATTITUDE", "VFR_HUD",
                 "BATTERY_STATUS", "HOME_POSITION", "EXTENDED_SYS_STATE", "EKF_STATUS_REPORT",
                 "VIBRATION", "WIND", "SCALED_IMU", "RAW_IMU", "SCALED_PRESSURE", "SYSTEM_TIME"):
        assert kind in seen["streamed"], kind
    assert seen["battery"].voltages[0] > 11_000 and seen["battery"].battery_remaining > 90
    assert abs(seen["system_time"].time_unix_usec / 1e6 - time.time()) < 3600  # a real date


def test_every_parameter_has_metadata_for_qgroundcontrol(connected):
    seen, rt = connected
    described = {p["name"]: p for p in seen["parameter_metadata"]["parameters"]}
    assert set(seen["params"]) == set(described)
    assert described["FENCE_ALT_MAX"]["units"] == "m"
    assert described["SIM_OMEGA0"]["units"] == "rad/s"


def test_the_parameters_qgroundcontrols_panels_read_exist(connected):
    seen, rt = connected
    have = set(seen["params"])
    missing = {name: panel for panel, names in PANEL_PARAMS.items() for name in names
               if name not in have}
    assert not missing, f"missing from firmware: {sorted(missing)}"
    for name in ("FENCE_ENABLE", "BATT_FS_LOW_ACT", "FRAME_CLASS"):
        assert seen["params"][name].param_type == mavlink.MAV_PARAM_TYPE_INT32
    assert seen["params"]["FRAME_CLASS"].param_value == 1  # QGroundControl: airframe set up
    assert math.isclose(seen["params"]["INS_ACCOFFS_X"].param_value, 0.001, rel_tol=1e-6)


def test_the_pilot_input_parameters_qgroundcontrol_reads_exist(connected):
    seen, rt = connected
    assert PILOT_INPUT_PARAMS <= set(seen["params"])
