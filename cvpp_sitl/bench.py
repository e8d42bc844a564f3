"""Benchmarks: every speed and latency figure the project quotes, measured side by side in one run.

Each measurement is a function returning plain numbers; :func:`run_all` collects them under the
stable keys of DESIGN.md's command-line contract, with the machine and options they ran with.
Tests never assert these figures (wall-clock time is not reproducible on a shared VM); the
README quotes them from ``cvpp-sitl bench``.
"""

from __future__ import annotations

import os
import platform
import time
from collections.abc import Callable

import numpy as np

from . import plant as pl
from .params import FaultSpec, SimParams, VehicleParams

# Targets from the issues, printed beside the measurements.
TARGETS = {
    "plant_step_us": ("<=", 12.0),
    "batch_vehicle_s_per_s.1000": (">=", 1500.0),
    "fly_realtime_factor": (">=", 50.0),
    "recorder_us_per_msg": ("<=", 10.0),
    "first_heartbeat_s": ("<=", 1.0),
    "command_ack_p99_ms": ("<=", 10.0),
    "square_speedup20_wall_fraction": ("<=", 1.0 / 15.0),
}


def _best_of(repeats: int, fn: Callable[[], float]) -> float:
    """Smallest of ``repeats`` timings: the VM's clock stalls add time, never subtract it."""
    return min(fn() for _ in range(repeats))


def _best_rate(repeats: int, fn: Callable[[], float]) -> float:
    """Largest of ``repeats`` rates (the same reasoning as :func:`_best_of`)."""
    return max(fn() for _ in range(repeats))


def _spinning_state(vehicle: VehicleParams, omega0: float, c: float) -> np.ndarray:
    a = vehicle.weight_n / (2 * vehicle.b1(omega0)) - c
    return pl.initial_state(vehicle, pos_m=(0, 0, 10), pitch_rad=[c, a, c, a],
                            omega0_rad_s=omega0)


def plant_step_us(steps: int = 100_000, repeats: int = 5) -> float:
    """Wall time of one scalar plant step (RK4 at 1 kHz, Python call included) [µs]."""
    vehicle = VehicleParams()
    sim = SimParams(ground_enabled=False)
    p = pl.Plant(vehicle, sim, _spinning_state(vehicle, 707.7, 0.18))
    p.set_fault(FaultSpec(1, 0.18))
    p.command(p.state[pl.PITCH].copy(), 707.7)
    p.step()  # compile / load the cached kernel outside the timing

    def once() -> float:
        t0 = time.perf_counter()
        for _ in range(steps):
            p.step()
        return (time.perf_counter() - t0) / steps * 1e6

    return _best_of(repeats, once)


def batch_vehicle_s_per_s(sizes=(1, 100, 1000), sim_s: float = 0.5, repeats: int = 3) -> dict:
    """Batch throughput: simulated vehicle-seconds per wall second, keyed by N (as str)."""
    vehicle = VehicleParams()
    sim = SimParams(ground_enabled=False)
    s = _spinning_state(vehicle, 707.7, 0.18)
    result = {}
    for n in sizes:
        b = pl.BatchPlant(np.tile(s, (n, 1)), vehicle, sim)
        b.set_fault(FaultSpec(1, 0.18))
        b.inputs[:, pl.U_PITCH_CMD] = s[pl.PITCH]
        b.inputs[:, pl.U_OMEGA0_CMD] = 707.7
        b.step()
        steps = max(round(sim_s / sim.dt_s), 100_000 // n)  # enough work to time small N

        def once(b=b, steps=steps) -> float:
            t0 = time.perf_counter()
            for _ in range(steps):
                b.step()
            return time.perf_counter() - t0

        wall = _best_of(repeats, once)
        result[str(n)] = n * steps * sim.dt_s / wall
    return result


def recorder_us_per_msg() -> float:
    """Flight recorder cost per message, a realistic topic mix, open and close included [µs]."""
    from .recorder import bench_recorder

    return _best_of(3, lambda: bench_recorder(n=50_000))


def fly_realtime_factor(recorder: bool = True) -> float:
    """Realtime factor of the headless square mission (experiment 1), recorder on or off."""
    from .flight import square_realtime_factor

    square_realtime_factor(recorder)  # first flight of the process loads numba's cache
    return _best_rate(3, lambda: square_realtime_factor(recorder))


def machine() -> dict:
    return {
        "python": platform.python_version(),
        "machine": platform.machine(),
        "cpus": os.cpu_count(),
        "numpy": np.__version__,
    }


def check_targets(report: dict) -> dict:
    """{key: {"value", "target", "met"}} for each figure the issues give a target for."""
    out = {}
    for key, (op, target) in TARGETS.items():
        value = report
        for part in key.split("."):
            value = value.get(part) if isinstance(value, dict) else None
        if value is None:
            continue
        met = value <= target if op == "<=" else value >= target
        out[key] = {"value": value, "target": f"{op} {target:g}", "met": bool(met)}
    return out


def run_all(sections: list[tuple[str, Callable[[], object]]] | None = None) -> dict:
    """Run every benchmark; returns the report dict (keys per DESIGN.md)."""
    sections = sections or default_sections()
    report: dict = {}
    for key, fn in sections:
        report[key] = fn()
    report["targets"] = check_targets(report)
    report["machine"] = machine()
    return report


def default_sections() -> list[tuple[str, Callable[[], object]]]:
    return [
        ("plant_step_us", plant_step_us),
        ("batch_vehicle_s_per_s", batch_vehicle_s_per_s),
        ("recorder_us_per_msg", recorder_us_per_msg),
        ("fly_realtime_factor", fly_realtime_factor),
        ("fly_realtime_factor_no_recorder", lambda: fly_realtime_factor(recorder=False)),
    ]
