"""The MAVLink edge of the vehicle, sans I/O: bytes in -> commands out, snapshot -> bytes out.

Owns: the endpoint (:mod:`.endpoint`: heartbeat, streams, commands with one ACK each, TIMESYNC,
FTP NAK), the protocol services (:mod:`.param_service`, :mod:`.mission_service`,
:mod:`.telemetry`, :mod:`.setpoints`, :mod:`.command_decode`) and our MAVLink dialect
(:mod:`.dialect`, the generated ``_mavlink_cvpp``). It decodes MAVLink into the autopilot's
vocabulary (``cvpp_sitl.autopilot.commands``, ``.snapshot``, ``.vocabulary``) and encodes the
vehicle snapshot back into MAVLink; degrees, 1e7-scaled integers and NED/FRD exist only here and
in ``model.frames``.

May import: ``model``, ``control``, ``autopilot``. Must not import: ``sim``, ``logs``, ``apps``,
``cli``, ``testing``; must not own a socket or read a clock (time comes in as ``now_us``).
"""

from .endpoint import CAPABILITIES, EndpointStats, MavlinkEndpoint
from .mission_service import MissionTimeouts

__all__ = ["MavlinkEndpoint", "EndpointStats", "CAPABILITIES", "MissionTimeouts"]
