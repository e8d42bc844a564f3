"""Sans-I/O MAVLink link layer of the vehicle: bytes in -> commands out, snapshot -> bytes out.

The public surface: :class:`MavlinkEndpoint` (:mod:`.endpoint`), :class:`VehicleSnapshot`
(:mod:`.snapshot`) and the command classes (:mod:`.commands`). The protocol services live in
:mod:`.param_service`, :mod:`.mission_service`, :mod:`.telemetry`, :mod:`.setpoints` and
:mod:`.command_decode`. Nothing here owns a socket or reads a clock.
"""

from .commands import (
    Arm,
    ChangeSpeed,
    ClearFault,
    Command,
    Disarm,
    InjectFault,
    Land,
    MissionCleared,
    MissionSetCurrent,
    MissionStart,
    MissionUploaded,
    Origin,
    ParamChanged,
    ParamStorage,
    PositionTarget,
    Reboot,
    ReplyKind,
    Reposition,
    ReturnToLaunch,
    SetMode,
    SpeedType,
    StorageAction,
    Takeoff,
)
from .endpoint import CAPABILITIES, EndpointStats, MavlinkEndpoint
from .mission_service import MissionTimeouts
from .snapshot import VehicleSnapshot

__all__ = [
    "MavlinkEndpoint",
    "EndpointStats",
    "CAPABILITIES",
    "MissionTimeouts",
    "VehicleSnapshot",
    "Command",
    "Origin",
    "ReplyKind",
    "Arm",
    "Disarm",
    "SetMode",
    "Takeoff",
    "Land",
    "ReturnToLaunch",
    "MissionStart",
    "SpeedType",
    "ChangeSpeed",
    "Reposition",
    "PositionTarget",
    "InjectFault",
    "ClearFault",
    "MissionUploaded",
    "MissionCleared",
    "MissionSetCurrent",
    "ParamChanged",
    "StorageAction",
    "ParamStorage",
    "Reboot",
]
