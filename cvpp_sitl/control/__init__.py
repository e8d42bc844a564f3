"""The onboard flight-control software: H∞ synthesis, the control law and the state estimator.

Owns: :mod:`.synthesis` (offline H∞ design with python-control, the only module here that may
import it), :mod:`.controller` (the onboard law: setpoint shaping, healthy and stuck-propeller
laws through T(ψ), allocation with anti-windup, ω0 ``auto``) and :mod:`.estimator` (the filter
the controller flies on).

May import: ``model``. Must not import: ``autopilot``, ``link``, ``sim``, ``logs``, ``apps``,
``cli``, ``testing``, pymavlink or sockets. Onboard code sees only what a flight controller sees:
its own commands, sensor measurements and its own estimates, never the plant's true state.
"""
