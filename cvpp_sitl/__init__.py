"""cvpp-sitl: MAVLink SITL emulator of a centrally-powered variable-pitch-propeller quadcopter."""

__version__ = "0.1.0"
