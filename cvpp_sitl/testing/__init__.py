"""Scripted mission tests against a running cvpp-sitl vehicle: a context manager and a fixture.

Start a vehicle on a free loopback port, at a chosen speedup, in this process (a thread) or as a
``cvpp-sitl run`` subprocess, and get the connection string a client uses::

    from pymavlink import mavutil
    from cvpp_sitl.testing import sitl

    with sitl(speedup=20) as vehicle:
        gcs = mavutil.mavlink_connection(vehicle.connection, source_system=255)
        gcs.mav.heartbeat_send(6, 8, 0, 0, 0)       # the vehicle answers the peers it has heard
        gcs.wait_heartbeat(timeout=5)

The vehicle listens on ``udpin:127.0.0.1:PORT``; ``vehicle.connection`` is the matching
client URL for pymavlink and MAVProxy (``udpout:127.0.0.1:PORT``) and ``vehicle.mavsdk_url``
the one for MAVSDK (``udpout://127.0.0.1:PORT``). Extra ``cvpp-sitl run`` options go in
``args`` (e.g. ``["--stuck-prop", "1", "--stuck-angle", "0.18"]``, ``["--param",
"SYS_FAILURE_EN=1"]``). The vehicle stops when the block ends (or after ``duration_s`` of
simulated time); a subprocess is stopped with SIGINT, then SIGTERM, then SIGKILL, so a test
never leaves one behind.

In pytest, the ``sitl_vehicle`` fixture (:mod:`cvpp_sitl.testing.pytest_plugin`, registered as a
pytest plugin, so any test in an environment with cvpp-sitl installed can ask for it) does the
same with defaults: speedup 20, in-process, flight log in the test's ``tmp_path``.
``vehicle.runtime`` (in-process only) gives access to the simulation itself. It runs in another
thread: sample the true state in a step hook, which runs in the loop's thread once per control
period, and copy what you keep (the plant swaps its state buffers every physics step)::

    track = []
    vehicle.runtime.step_hooks.append(
        lambda rt: track.append((rt.vehicle.now_us, *rt.vehicle.plant.state[0:3])))

This package is the test aids' layer, above all others: it may import every layer (the harness
builds a runtime from the command line's own parser), :mod:`.fake_gcs` (an in-memory ground
station for the link layer's tests) and :mod:`.pytest_plugin` live here too. The product must not
import it (``tests/test_layers.py`` checks).
"""

from __future__ import annotations

import contextlib
import os
import subprocess
import threading
import time
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field

from cvpp_sitl.apps.process import stop_process, vehicle_process

__all__ = ["SitlVehicle", "sitl", "stop_process", "wait_until"]


@dataclass
class SitlVehicle:
    """A running vehicle: where to connect, and (in-process) the runtime itself."""

    port: int
    connection: str  # pymavlink / MAVProxy URL of the client side
    mavsdk_url: str
    log_path: str | None = None
    runtime: object | None = None  # cvpp_sitl.sim.runtime.Runtime when in-process
    process: subprocess.Popen | None = None
    output: list[str] = field(default_factory=list)  # subprocess stdout lines so far


def _parse_args(args: Sequence[str]):
    """Parse extra ``cvpp-sitl run`` options with the real parser (in-process mode)."""
    from cvpp_sitl.cli import build_parser

    return build_parser().parse_args(["run", *args])


@contextlib.contextmanager
def sitl(speedup: float = 20.0, *, args: Sequence[str] = (), subprocess_mode: bool = False,
         log_path: str | os.PathLike | None = None, duration_s: float | None = None,
         startup_timeout_s: float = 30.0) -> Iterator[SitlVehicle]:
    """Run a vehicle for the ``with`` block; yields a :class:`SitlVehicle`.

    ``log_path`` None writes no flight log; the parameters are not stored either (``--params
    none``) unless ``args`` give ``--params``. ``subprocess_mode`` runs ``python -m cvpp_sitl
    run`` (what a user runs), else a thread in this process (faster to start, and the runtime
    is reachable for assertions).
    """
    extra = list(args)
    if "--params" not in extra:  # a test vehicle starts from the defaults and stores nothing
        extra += ["--params", "none"]
    extra += ["--speedup", repr(float(speedup)),
              "--log", "none" if log_path is None else str(log_path)]
    if duration_s is not None:
        extra += ["--duration-s", repr(float(duration_s))]
    if subprocess_mode:
        with _subprocess_vehicle(extra, startup_timeout_s) as vehicle:
            vehicle.log_path = None if log_path is None else str(log_path)
            yield vehicle
    else:
        with _inprocess_vehicle([*extra, "--link", "udpin:127.0.0.1:0"], log_path) as vehicle:
            yield vehicle


@contextlib.contextmanager
def _inprocess_vehicle(extra: list[str], log_path) -> Iterator[SitlVehicle]:
    from cvpp_sitl.cli.run import build_runtime

    runtime = build_runtime(_parse_args(extra))
    runtime.open()
    port = int(runtime.bound_links()[0].rsplit(":", 1)[1])
    errors: list[BaseException] = []

    def main() -> None:
        try:
            runtime.run(install_signals=False)
        except BaseException as exc:  # noqa: BLE001 - reported to the test below
            errors.append(exc)

    thread = threading.Thread(target=main, name="cvpp-sitl", daemon=True)
    thread.start()
    try:
        yield SitlVehicle(port, f"udpout:127.0.0.1:{port}", f"udpout://127.0.0.1:{port}",
                          None if log_path is None else str(log_path), runtime=runtime)
    finally:
        runtime.request_stop()
        thread.join(timeout=30)
        if errors:
            raise errors[0]
        if thread.is_alive():
            raise RuntimeError("the vehicle's loop did not stop within 30 s of the request")


@contextlib.contextmanager
def _subprocess_vehicle(extra: list[str], startup_timeout_s: float) -> Iterator[SitlVehicle]:
    with vehicle_process(extra, startup_timeout_s) as vp:
        yield SitlVehicle(vp.port, f"udpout:127.0.0.1:{vp.port}", f"udpout://127.0.0.1:{vp.port}",
                          process=vp.process, output=vp.output)


def wait_until(predicate, timeout_s: float, interval_s: float = 0.05) -> bool:
    """Poll ``predicate()`` until it is true or ``timeout_s`` of wall time passed."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(interval_s)
    return bool(predicate())

