"""The digest of every datagram a reading ground station gets in a seeded flight, for checking
that a change to telemetry or the endpoint keeps what goes on the wire against another checkout.

    cd /tmp && PYTHONPATH=/path/to/checkout-a python /path/to/this/script.py
    cd /tmp && PYTHONPATH=/path/to/checkout-b python /path/to/this/script.py

The flight (seed 7, the hop mission of tests/test_determinism.py started at 1 s, wind 3 m/s
from 1 deg, propeller 1 jammed at 0.08 rad at 6 s, the log on) runs 14 simulated seconds as
fast as it can, with one UDP client on loopback that heartbeats once per simulated second and
reads everything. The runtime's clock follows simulated time (as `scripts/profile_run.py
--callgrind` does) and the Unix epoch of SYSTEM_TIME starts at 0, so the datagrams depend on the
code only. Prints the number of datagrams and their SHA-256.
"""

from __future__ import annotations

import hashlib
import socket
import sys
import tempfile
from pathlib import Path

TESTS = Path(__file__).resolve().parent.parent / "tests"
SIM_US = 14_000_000
JAM_AT_US = 6_000_000


def main() -> int:
    sys.path.insert(0, str(TESTS))
    from test_determinism import write_mission

    from cvpp_sitl.cli import build_parser
    from cvpp_sitl.cli.run import build_runtime
    from cvpp_sitl.link.dialect import Packer
    from cvpp_sitl.link.dialect import mavlink as mav
    from cvpp_sitl.model.params import FaultSpec

    d = Path(tempfile.mkdtemp())
    mission = d / "hop.plan"
    write_mission(mission)
    args = build_parser().parse_args([
        "run", "--seed", "7", "--mission", str(mission), "--auto-start-s", "1.0",
        "--duration-s", repr(SIM_US * 1e-6), "--param", "FS_GCS_ENABLE=0", "--wind", "3,1",
        "--speedup", "0", "--link", "udpin:127.0.0.1:0", "--log", str(d / "flight.mcap"),
        "--quiet",
    ])  # fmt: skip
    rt = build_runtime(args)
    rt.open()

    def clock() -> float:
        return rt.vehicle.now_us * 1e-6 / 30.0

    rt.clock = clock
    if rt.transport is not None:
        rt.transport.clock = clock
    rt._unix_start_us = 0
    client = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    client.bind(("127.0.0.1", 0))
    client.setblocking(False)
    port = int(rt.bound_links()[0].rsplit(":", 1)[1])
    heartbeat = Packer(255, 190).pack(mav.MAVLink_heartbeat_message(6, 8, 0, 0, 0, 3))
    digest, count, next_hb, jammed = hashlib.sha256(), 0, 0, False
    try:
        while rt.vehicle.now_us < SIM_US:
            if rt.vehicle.now_us >= next_hb:
                client.sendto(heartbeat, ("127.0.0.1", port))
                next_hb += 1_000_000
            while True:
                try:
                    data = client.recv(65535)
                except BlockingIOError:
                    break
                digest.update(data)
                count += 1
            if not jammed and rt.vehicle.now_us >= JAM_AT_US:
                jammed = rt.vehicle.set_fault(FaultSpec(1, 0.08), "script") or True
            rt.step()
    finally:
        rt.close()
        client.close()
    print(count, digest.hexdigest())
    return 0


if __name__ == "__main__":
    sys.exit(main())
