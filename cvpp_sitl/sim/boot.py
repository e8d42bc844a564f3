"""Heartbeats while the vehicle boots: the first HEARTBEAT goes out before the heavy start-up.

Building the vehicle (the offline H∞ design with python-control, numba's compiled kernels) takes
a second or more; ground stations should see the vehicle at once, as they see ArduPilot while it
boots. :class:`BootHeartbeat` sends HEARTBEAT (system_status BOOT, the vehicle's identity) on
every link from a background thread every ``period_s`` of wall time until stopped; the loop then
takes over. It uses pymavlink's ``minimal`` dialect (HEARTBEAT has the same id and CRC in every
dialect), which loads in a few milliseconds where the full codec takes a few hundred.
"""

from __future__ import annotations

import threading

from pymavlink.dialects.v20 import minimal as mav


class BootHeartbeat:
    """Context manager: HEARTBEAT(BOOT) to every link of ``transport`` until the block ends."""

    def __init__(self, transport, sysid: int = 1, period_s: float = 0.5):
        self.transport = transport
        self.period_s = period_s
        self.sent = 0
        self._mav = mav.MAVLink(None, srcSystem=sysid, srcComponent=1)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="boot-heartbeat", daemon=True)

    def _run(self) -> None:
        while True:
            msg = mav.MAVLink_heartbeat_message(
                type=mav.MAV_TYPE_QUADROTOR, autopilot=mav.MAV_AUTOPILOT_ARDUPILOTMEGA,
                base_mode=mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, custom_mode=0,
                system_status=mav.MAV_STATE_BOOT, mavlink_version=3)
            self.transport.send(None, bytes(msg.pack(self._mav)))
            self._mav.seq = (self._mav.seq + 1) % 256
            self.sent += 1
            if self._stop.wait(self.period_s):
                return

    def __enter__(self) -> BootHeartbeat:
        self._thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self._stop.set()
        self._thread.join()


def boot_sysid(sysid: int | None, params_file: str | None, default: int | None = 1):
    """The system id to heartbeat with while booting: ``sysid``, else the parameter file's
    SYSID_THISMAV, else ``default`` (a bad file is reported by the runtime itself, later).

    Here, not in sim/runtime.py, so that `cvpp-sitl run` heartbeats before it imports the
    stack (numba, NumPy, the dialect: 0.7 s; issue 14)."""
    from cvpp_sitl.autopilot.paramstore import ParamFile

    if sysid is not None:
        return sysid if 1 <= sysid <= 255 else 1
    if params_file:
        try:
            value = ParamFile.open(params_file).values().get("SYSID_THISMAV")
        except ValueError:
            return default
        if value is not None and value == int(value) and 1 <= value <= 255:
            return int(value)
    return default
