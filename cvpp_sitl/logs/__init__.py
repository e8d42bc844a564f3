"""Flight logs: the MCAP recorder, the log tools and replay / re-simulation.

Owns: :mod:`.recorder` (every state, command and MAVLink message to MCAP, crash-safe, Foxglove
schemas), :mod:`.logtools` (``log info / plot / export / recover``) and :mod:`.replay`
(telemetry re-sent to ground stations, or the run re-simulated from its recorded inputs).

May import: ``model``, ``control``, ``autopilot``, ``link``, ``sim``. Must not import: ``apps``,
``cli``, ``testing``; must not block the loop on disk.
"""
