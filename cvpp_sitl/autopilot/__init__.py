"""One simulated vehicle and its autopilot: modes, missions, parameters, and the words the link
uses to talk to it.

Owns: :mod:`.commander` (flight modes, arming, failsafes, the reference to fly),
:mod:`.mission` (mission items, QGC .plan / WPL 110 files, the executor), :mod:`.paramstore`
(the parameter table), :mod:`.vehicle` (plant, estimator, controller and commander stepped
together), and the vocabulary the link speaks to it: :mod:`.commands` (decoded commands),
:mod:`.snapshot` (the vehicle state for telemetry) and :mod:`.vocabulary` (modes, landed
states, results, severities; the link maps them to MAVLink numbers).

May import: ``model``, ``control``. The MAV_CMD and MAV_FRAME numbers of mission items (which
the mission file formats store) are its own, in :mod:`.vocabulary`; pymavlink's common dialect
is imported only to name an unsupported number in an error. Must not import: ``link``,
``sim``, ``logs``, ``apps``, ``cli``, ``testing``; must not know MAVLink bytes or sockets.
"""
