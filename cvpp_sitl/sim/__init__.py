"""The real-time side of ``cvpp-sitl run``: the lockstep loop, sockets, pacing, boot heartbeat.

Owns: :mod:`.runtime` (the loop: receive, step the vehicle, telemetry, record, pace),
:mod:`.transport` (udpout / udpin / tcpin links), :mod:`.pacing` (absolute-deadline pacing at
any speedup) and :mod:`.boot` (heartbeats while the vehicle is built).

May import: ``model``, ``control``, ``autopilot``, ``link``. Must not import: ``logs``, ``apps``,
``cli``, ``testing`` (the recorder is handed in); holds no protocol or physics logic of its own.
"""
