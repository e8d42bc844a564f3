"""Many vehicles: `cvpp-sitl swarm 2` flies two vehicles at once on one ground-station link.

The ground station is one UDP socket, as QGroundControl's UDP link on 14550: both vehicles send
to it (``--link udpout:127.0.0.1:PORT``, shared by every instance), it learns each vehicle's
address from what arrives and sends every command to all of them (as QGroundControl does); each
vehicle acts only on what is addressed to its system id (1 + instance). Both take off, fly and
land while the other does; their homes are ``--spacing`` metres apart.
"""

import socket
import threading
import time

import pytest

from cvpp_sitl.apps.process import stop_process
from cvpp_sitl.cli import build_parser
from cvpp_sitl.cli.run import instance_links, instance_sysid
from cvpp_sitl.link.dialect import Packer, parse_datagram
from cvpp_sitl.link.dialect import mavlink as mav

pytestmark = pytest.mark.e2e


class OneLinkGcs:
    """One UDP socket for every vehicle; a reader thread keeps the latest messages per system."""

    def __init__(self) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.settimeout(0.2)
        self.port = self.sock.getsockname()[1]
        self.addresses: dict[int, tuple] = {}  # sysid -> the vehicle's address
        self.latest: dict[tuple[int, str], object] = {}
        self.acks: list = []
        self.packer = Packer(255, 190)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._read, daemon=True)
        self._thread.start()

    def _read(self) -> None:
        while not self._stop.is_set():
            try:
                data, addr = self.sock.recvfrom(65535)
            except TimeoutError:
                continue
            except OSError:
                return
            for msg in parse_datagram(data)[0]:
                sysid = msg.get_srcSystem()
                self.addresses[sysid] = addr
                self.latest[(sysid, msg.get_type())] = msg
                if msg.get_type() == "COMMAND_ACK":
                    self.acks.append((sysid, msg))

    def send(self, msg) -> None:
        data = self.packer.pack(msg)
        for addr in list(self.addresses.values()):
            self.sock.sendto(data, addr)

    def command(self, sysid: int, command: int, *params: float, timeout_s: float = 20.0):
        p = list(params) + [0.0] * (7 - len(params))
        deadline = time.monotonic() + timeout_s
        confirmation = 0
        while time.monotonic() < deadline:
            start = len(self.acks)
            self.send(mav.MAVLink_command_long_message(sysid, 1, command, confirmation, *p))
            resend = time.monotonic() + 1.0
            while time.monotonic() < resend:
                for s, ack in self.acks[start:]:
                    if s == sysid and ack.command == command:
                        return ack.result
                time.sleep(0.02)
            confirmation += 1
        raise AssertionError(f"vehicle {sysid}: no COMMAND_ACK for {command}")

    def heartbeat(self) -> None:
        self.send(mav.MAVLink_heartbeat_message(mav.MAV_TYPE_GCS, mav.MAV_AUTOPILOT_INVALID, 0,
                                                0, mav.MAV_STATE_ACTIVE, 3))

    def wait(self, predicate, timeout_s: float) -> bool:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            self.heartbeat()
            if predicate():
                return True
            time.sleep(0.2)
        return predicate()

    def close(self) -> None:
        self._stop.set()
        self.sock.close()
        self._thread.join(timeout=2)


def test_instance_offsets_follow_arducopters_convention():
    parse = build_parser(only="run").parse_args
    args = parse(["run", "--instance", "3"])
    assert instance_sysid(args) == 4
    assert instance_links((), 3) == ("udpout:127.0.0.1:14550", "udpout:127.0.0.1:14543")
    assert instance_links(("tcpin:127.0.0.1:5760", "udpout:127.0.0.1:14550", "udpin:0.0.0.0:0"),
                          2) == ("tcpin:127.0.0.1:5780", "udpout:127.0.0.1:14550",
                                 "udpin:0.0.0.0:0")
    assert instance_sysid(parse(["run", "--instance", "3", "--sysid", "9"])) == 9


def test_swarm_of_two_flies_both_on_one_gcs_link(tmp_path):
    import subprocess
    import sys

    gcs = OneLinkGcs()
    cmd = [sys.executable, "-m", "cvpp_sitl", "swarm", "2", "--spacing", "8", "--speedup", "10",
           "--link", f"udpout:127.0.0.1:{gcs.port}", "--log", "none", "--quiet",
           "--param", "DISARM_DELAY=0", "--duration-s", "400"]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                            cwd=tmp_path)
    out: list[str] = []
    threading.Thread(target=lambda: out.extend(proc.stdout), daemon=True).start()
    try:
        assert gcs.wait(lambda: {1, 2} <= set(gcs.addresses) or proc.poll() is not None, 90)
        assert proc.poll() is None, out
        hb = {s: gcs.latest[(s, "HEARTBEAT")] for s in (1, 2)}
        assert all(h.autopilot == mav.MAV_AUTOPILOT_ARDUPILOTMEGA for h in hb.values())
        for sysid in (1, 2):
            assert gcs.command(sysid, mav.MAV_CMD_DO_SET_MODE, 1, 4) == 0  # GUIDED
            # arm once the pre-arm checks pass (the navigation filter aligns in 1.3 s)
            deadline = time.monotonic() + 30
            while (gcs.command(sysid, mav.MAV_CMD_COMPONENT_ARM_DISARM, 1) != 0
                   and time.monotonic() < deadline):
                time.sleep(0.2)
            assert gcs.command(sysid, mav.MAV_CMD_COMPONENT_ARM_DISARM, 1) == 0
        for sysid, alt in ((1, 4.0), (2, 6.0)):
            assert gcs.command(sysid, mav.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, alt) == 0

        def altitude(sysid):
            pos = gcs.latest.get((sysid, "GLOBAL_POSITION_INT"))
            return None if pos is None else pos.relative_alt / 1000.0

        assert gcs.wait(lambda: (altitude(1) or 0) > 3.8 and (altitude(2) or 0) > 5.8, 90)
        # each flew its own command: vehicle 1 nearer its 4 m than vehicle 2's 6 m (its EKF
        # altitude read 4.58 m once in a loaded suite run: baro and GPS noise, the climb's
        # overshoot)
        assert altitude(1) < 5.0
        p1 = gcs.latest[(1, "GLOBAL_POSITION_INT")]
        p2 = gcs.latest[(2, "GLOBAL_POSITION_INT")]
        east_m = (p2.lon - p1.lon) * 1e-7 * 111_320.0 * 0.6767  # cos(47.4 deg)
        assert east_m == pytest.approx(8.0, abs=0.5)  # the homes --spacing apart
        for sysid in (1, 2):
            assert gcs.command(sysid, mav.MAV_CMD_NAV_LAND) == 0

        def landed(sysid):
            hb = gcs.latest[(sysid, "HEARTBEAT")]
            return not hb.base_mode & mav.MAV_MODE_FLAG_SAFETY_ARMED

        assert gcs.wait(lambda: landed(1) and landed(2), 120)
    finally:
        stop_process(proc)
        gcs.close()
    assert proc.returncode == 0, "\n".join(out)
    banner = "".join(out)
    assert "[vehicle 0] cvpp-sitl" in banner and "[vehicle 1] cvpp-sitl" in banner
    assert "vehicle sysid 2" in banner
