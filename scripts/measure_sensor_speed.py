"""Realtime factor of the headless square with each sensor model, with and without a recorder.

``.venv/bin/python scripts/measure_sensor_speed.py`` prints "sensors, with recorder, without"
twice per model (best of two flights without). Wall-clock figures: compare them side by side on
one machine, never across runs (README, "Speed").
"""

import tempfile
from pathlib import Path

from cvpp_sitl.apps.flight import SQUARE_PLAN, FlightOptions, fly
from cvpp_sitl.autopilot.mission import load_mission
from cvpp_sitl.logs.recorder import Recorder
from cvpp_sitl.model.params import FaultSpec

m = load_mission(SQUARE_PLAN)
for sensors in ("state", "avionics", "state", "avionics"):
    opt = FlightOptions(fault=FaultSpec(1, 0.18), hover_s=0.0, sensors=sensors)
    no_rec = max(fly(m, options=opt).realtime_factor for _ in range(2))
    with tempfile.TemporaryDirectory() as tmp:
        rec = Recorder(Path(tmp) / "b.mcap", {})
        try:
            with_rec = fly(m, options=opt, recorder=rec).realtime_factor
        finally:
            rec.close()
    print(sensors, round(with_rec, 1), round(no_rec, 1), flush=True)
