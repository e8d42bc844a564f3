"""One simulated vehicle and its autopilot: modes, missions, parameters, and the words the link
uses to talk to it.

Owns: :mod:`.commander` (flight modes, arming, failsafes, the reference to fly),
:mod:`.mission` (mission items, QGC .plan / WPL 110 files, the executor), :mod:`.paramstore`
(the parameter table), :mod:`.vehicle` (plant, estimator, controller and commander stepped
together), and the vocabulary the link speaks to it: :mod:`.commands` (decoded commands),
:mod:`.snapshot` (the vehicle state for telemetry) and :mod:`.vocabulary` (modes, landed
states, results, severities; the link maps them to MAVLink numbers).

May import: ``model``, ``control``; pymavlink's enum numbers for mission items (MAV_CMD,
MAV_FRAME), which the mission file formats store. Must not import: ``link``, ``sim``, ``logs``,
``apps``, ``cli``, ``testing``; must not know MAVLink bytes or sockets.
"""
