"""Option checks the batch tools share (the fault campaign, the detector soak)."""

from __future__ import annotations

import math

from cvpp_sitl.autopilot.vehicle import SENSOR_MODELS

__all__ = ["check_jobs_and_sensors"]


def check_jobs_and_sensors(jobs: object, sensors: str, snr_db: float) -> None:
    """ValueError unless ``jobs`` is a positive integer, ``sensors`` a sensor model the vehicle
    knows, and ``snr_db`` infinite with the avionics sensors (the SNR noise belongs to the
    paper's full-state sensor model)."""
    if not (isinstance(jobs, int) and jobs >= 1):
        raise ValueError(f"jobs must be a positive integer, got {jobs!r}")
    if sensors not in SENSOR_MODELS:
        raise ValueError(f"sensors must be one of {', '.join(map(repr, SENSOR_MODELS))}, got "
                         f"{sensors!r}")
    if sensors == "avionics" and math.isfinite(snr_db):
        raise ValueError("the SNR noise is the full-state sensor model's: snr_db must be "
                         "inf with sensors='avionics'")
