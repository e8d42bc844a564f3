"""cvpp-sitl: MAVLink SITL emulator of a centrally-powered variable-pitch-propeller quadcopter."""

from ._codecache import install as _install_code_cache

__version__ = "0.1.0"

# Where Python writes no bytecode, the package's compiled code is cached (issue 14: start-up).
_install_code_cache(__name__, exclude=(f"{__name__}.testing",))
