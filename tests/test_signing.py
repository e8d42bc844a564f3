"""Issue 11, item 8: MAVLink 2 signing per the specification, tested against pymavlink's and
MAVProxy's own signing (MAVSDK's native binding has no signing API: checked below).

Found: no signing and no other way to restrict who commands the vehicle: SETUP_SIGNING was
ignored and a command signed with a random key was accepted.
"""

from __future__ import annotations

import hashlib
import os
import struct
import time

import pytest
from mavproxy_driver import MavProxy, find_mavproxy
from pymavlink import mavutil

from cvpp_sitl.autopilot.paramstore import ParamStore
from cvpp_sitl.link import MavlinkEndpoint
from cvpp_sitl.link import signing as sg
from cvpp_sitl.link.dialect import Packer, parse_datagram
from cvpp_sitl.link.dialect import mavlink as mav
from cvpp_sitl.sim.runtime import RunConfig, Runtime
from cvpp_sitl.testing import sitl, wait_until

KEY = hashlib.sha256(b"correct horse battery staple").digest()
OTHER = os.urandom(32)
NOW_TS = sg.timestamp_of_unix(time.time())


@pytest.fixture(autouse=True)
def _now_ts():
    """NOW_TS is the wall clock at the start of each test: a vehicle refuses a new stream more
    than a minute behind its clock, and the whole suite reaches this file minutes after import."""
    global NOW_TS
    NOW_TS = sg.timestamp_of_unix(time.time())


def _pymavlink(key: bytes | None, sysid: int = 255, link_id: int = 1, ts: int | None = None,
               compid: int = 190) -> mav.MAVLink:
    """pymavlink's own signing (the generated MAVLink class), as a client sets it up; ``ts``
    defaults to NOW_TS."""
    ts = NOW_TS if ts is None else ts
    m = mav.MAVLink(None, srcSystem=sysid, srcComponent=compid)
    if key is not None:
        m.signing.secret_key = key
        m.signing.link_id = link_id
        m.signing.timestamp = ts
        m.signing.sign_outgoing = True
    return m


def _pack(m: mav.MAVLink, msg) -> bytes:
    data = bytes(msg.pack(m))
    m.seq = (m.seq + 1) % 256
    return data


def _arm(target: int = 1):
    """A command the endpoint answers itself (REQUEST_MESSAGE AUTOPILOT_VERSION): ACCEPTED."""
    return mav.MAVLink_command_long_message(target, 1, mav.MAV_CMD_REQUEST_MESSAGE, 0,
                                            mav.MAVLINK_MSG_ID_AUTOPILOT_VERSION, 0, 0, 0, 0,
                                            0, 0)


def _endpoint(key: bytes | None = KEY) -> MavlinkEndpoint:
    return MavlinkEndpoint(ParamStore(), signing=sg.Signing(key, NOW_TS))


def _acks(ep: MavlinkEndpoint) -> list:
    return [m for _, d in ep.flush() for m in parse_datagram(d)[0] if m.get_type() == "COMMAND_ACK"]


# --- keys -----------------------------------------------------------------------------------


def test_keys_are_64_hex_digits_or_a_passphrase_hashed_as_mavproxy_does():
    from MAVProxy.modules.mavproxy_signing import SigningModule

    assert sg.parse_key(KEY.hex()) == KEY
    assert sg.parse_key(KEY.hex().upper()) == KEY
    mavproxy_key = SigningModule.passphrase_to_key(None, "correct horse battery staple")
    assert sg.parse_key("correct horse battery staple") == mavproxy_key == KEY
    with pytest.raises(ValueError):
        sg.parse_key("")


# --- incoming -------------------------------------------------------------------------------


def test_signed_commands_are_accepted_unsigned_and_wrongly_signed_refused():
    ep = _endpoint()
    good, bad, plain = _pymavlink(KEY), _pymavlink(OTHER, sysid=254), _pymavlink(None, 253)
    ep.receive(_pack(plain, _arm()), 0, 0)
    ep.receive(_pack(bad, _arm()), 1, 0)
    assert _acks(ep) == [] and not ep.last_datagram_valid
    assert ep.signing.stats.refused_unsigned == 1 and ep.signing.stats.bad_signature == 1
    ep.receive(_pack(good, _arm()), 2, 0)
    (ack,) = _acks(ep)
    assert ack.result == mav.MAV_RESULT_ACCEPTED and ep.last_datagram_valid


def test_a_replayed_frame_is_refused_and_radio_status_passes_unsigned():
    ep = _endpoint()
    frame = _pack(_pymavlink(KEY), _arm())
    ep.receive(frame, 0, 0)
    ep.receive(frame, 0, 0)  # the same timestamp again: a replay
    assert len(_acks(ep)) == 1 and ep.signing.stats.replayed == 1
    radio = _pack(_pymavlink(None, sysid=51, compid=68),
                  mav.MAVLink_radio_status_message(200, 190, 100, 10, 20, 0, 0))
    ep.receive(radio, 3, 0)
    assert ep.last_datagram_valid and ep.signing.stats.accepted_unsigned == 1


def test_a_forged_future_timestamp_blocks_nothing():
    # pymavlink 2.4.x records a frame's timestamp before checking its signature, so one forged
    # frame with a far-future timestamp blocks its stream; the vehicle checks first.
    ep = _endpoint()
    gcs = _pymavlink(KEY)
    ep.receive(_pack(gcs, _arm()), 0, 0)
    forged = bytearray(_pack(_pymavlink(KEY, ts=NOW_TS + 10**10), _arm()))
    forged[-1] ^= 0xFF  # the signature no longer matches; the timestamp says "far future"
    ep.receive(bytes(forged), 0, 0)
    assert ep.signing.stats.bad_signature == 1
    assert ep.signing.timestamp < NOW_TS + 10**9  # the forgery did not move our timestamp
    ep.receive(_pack(gcs, _arm()), 0, 0)  # the next valid frame of the same stream
    assert len(_acks(ep)) == 2


def test_timestamps_are_per_link_id_sysid_and_compid():
    ep = _endpoint()
    a = _pymavlink(KEY, sysid=255, link_id=1, ts=NOW_TS + 1000)
    b = _pymavlink(KEY, sysid=254, link_id=1, ts=NOW_TS)  # behind a, another stream
    c = _pymavlink(KEY, sysid=255, link_id=2, ts=NOW_TS)  # a's system on another link id
    for _ in range(3):
        for m in (a, b, c):
            ep.receive(_pack(m, _arm()), 0, 0)
    assert len(_acks(ep)) == 9


def test_a_new_stream_more_than_a_minute_behind_is_refused():
    ep = _endpoint()
    old = _pymavlink(KEY, ts=NOW_TS - 7_000_000)  # 70 s behind the vehicle's clock
    ep.receive(_pack(old, _arm()), 0, 0)
    assert _acks(ep) == [] and ep.signing.stats.too_old == 1


def test_signing_off_accepts_everything_and_signs_nothing():
    ep = _endpoint(key=None)
    ep.receive(_pack(_pymavlink(OTHER), _arm()), 0, 0)
    ep.receive(_pack(_pymavlink(None, 254), _arm()), 0, 0)
    ep.heartbeat()
    out = ep.flush()
    assert sum(m.get_type() == "COMMAND_ACK" for _, d in out for m in parse_datagram(d)[0]) == 2
    assert all(not d[2] & mav.MAVLINK_IFLAG_SIGNED for _, d in out)


# --- outgoing -------------------------------------------------------------------------------


def test_every_frame_sent_is_signed_and_pymavlink_with_the_key_verifies_it():
    ep = _endpoint()
    ep.heartbeat()
    ep.statustext(6, "hello")
    client = _pymavlink(KEY)
    client.signing.timestamp = 0  # receivers check against their own clock; ours is "now"
    frames = [d for _, d in ep.flush()]
    stamps = []
    for frame in frames:
        assert frame[2] & mav.MAVLINK_IFLAG_SIGNED
        msg = client.decode(bytearray(frame))  # raises MAVError on a bad signature
        assert msg.get_signed()
        stamps.append(int.from_bytes(frame[-12:-6], "little"))
    assert stamps == sorted(set(stamps)) and stamps[0] >= NOW_TS  # monotonic, not behind wall
    wrong = _pymavlink(OTHER)
    with pytest.raises(mav.MAVError, match="signature"):
        wrong.decode(bytearray(frames[0]))


# --- SETUP_SIGNING --------------------------------------------------------------------------


def _setup(key: bytes, ts: int, signer: mav.MAVLink):
    return _pack(signer, mav.MAVLink_setup_signing_message(1, 1, list(key), ts))


def test_setup_signing_is_refused_while_signing_is_off():
    ep = _endpoint(key=None)
    ep.receive(_setup(KEY, NOW_TS, _pymavlink(None)), 0, 0)
    assert not ep.signing.enabled
    texts = "".join(m.text for _, d in ep.flush() for m in parse_datagram(d)[0]
                    if m.get_type() == "STATUSTEXT")
    assert "SETUP_SIGNING refused" in texts


def test_setup_signing_on_a_signed_link_changes_or_disables_the_key():
    ep = _endpoint()
    ep.receive(_setup(OTHER, NOW_TS + 5, _pymavlink(None)), 0, 0)  # unsigned: refused
    assert ep.signing.key == KEY
    ep.receive(_setup(OTHER, NOW_TS + 5, _pymavlink(OTHER)), 0, 0)  # wrong key: refused
    assert ep.signing.key == KEY
    gcs = _pymavlink(KEY)
    ep.receive(_setup(OTHER, NOW_TS + 5, gcs), 0, 0)  # signed with the current key
    assert ep.signing.key == OTHER
    ep.receive(_pack(gcs, _arm()), 0, 0)  # the old key no longer works
    ep.flush()
    ep.receive(_pack(_pymavlink(OTHER), _arm()), 0, 0)
    assert len(_acks(ep)) == 1
    ep.receive(_setup(bytes(32), 0, _pymavlink(OTHER, link_id=7)), 0, 0)
    assert not ep.signing.enabled  # all-zero key and timestamp: signing off


# --- the runtime and its log ----------------------------------------------------------------


def test_the_key_never_reaches_the_log(tmp_path):
    from cvpp_sitl.cli import build_parser
    from cvpp_sitl.cli.run import build_runtime
    from cvpp_sitl.logs.logtools import open_log

    log = tmp_path / "signed.mcap"
    args = build_parser().parse_args(
        ["run", "--link", "udpin:127.0.0.1:0", "--log", str(log), "--params", "none",
         "--speedup", "0", "--signing-key", "correct horse battery staple"])
    rt = build_runtime(args)
    gcs = _pymavlink(KEY)
    rt.feed(_pack(gcs, _arm()), 0)
    rt.feed(_setup(OTHER, NOW_TS, gcs), 0)
    for _ in range(50):
        rt.step()
    rt.close()
    data = log.read_bytes()
    for secret in (KEY, OTHER, b"correct horse battery staple", KEY.hex().encode()):
        assert secret not in data
    inbound = open_log(log, ["/mavlink/in"]).json_messages("/mavlink/in")
    import base64

    raws = [base64.b64decode(v["raw"]) for _, v in inbound]
    assert raws and all(not r[2] & mav.MAVLINK_IFLAG_SIGNED for r in raws)  # stripped
    (setup,) = [v for _, v in inbound if v["name"] == "SETUP_SIGNING"]
    assert setup["fields"]["secret_key"] == [255] * 32


def test_an_unsigned_peer_gets_no_telemetry_while_signing_is_on():
    rt = Runtime(RunConfig(links=("udpin:127.0.0.1:0",), speedup=0.0, signing_key=KEY))
    confirmed = []
    rt.transport = type("T", (), {"confirm": lambda self, link: confirmed.append(link),
                                  "send": lambda self, link, data: None,
                                  "recv_all": lambda self: [],
                                  "close": lambda self: None})()
    rt.feed(_pack(_pymavlink(None), _arm()), 5)
    rt.feed(_pack(_pymavlink(KEY), _arm()), 6)
    assert confirmed == [6]


# --- end to end: pymavlink and MAVProxy ------------------------------------------------------

@pytest.mark.e2e
def test_pymavlink_clients_with_without_and_with_a_wrong_key(monkeypatch):
    # pymavlink signs MAVLink 2 only: a signing client selects it before connecting (else
    # mavutil switches on the first MAVLink 2 byte and rebuilds its codec without the key)
    monkeypatch.setenv("MAVLINK20", "1")
    mavutil.set_dialect(mavutil.current_dialect)
    with sitl(speedup=20, args=["--signing-key", KEY.hex()]) as vehicle:
        def client(key):
            c = mavutil.mavlink_connection(vehicle.connection, source_system=255,
                                           source_component=190)
            if key is not None:
                c.setup_signing(key, sign_outgoing=True)
            return c

        def acked(c) -> bool:
            for _ in range(20):
                c.mav.heartbeat_send(6, 8, 0, 0, 0)
                c.mav.command_long_send(1, 1, mav.MAV_CMD_COMPONENT_ARM_DISARM, 0, 0, 0, 0, 0,
                                        0, 0, 0)
                if c.recv_match(type="COMMAND_ACK", blocking=True, timeout=0.25):
                    return True
            return False

        good, none, wrong = client(KEY), client(None), client(OTHER)
        try:
            good.mav.heartbeat_send(6, 8, 0, 0, 0)  # a peer: the vehicle streams to it
            assert good.wait_heartbeat(timeout=10) is not None  # signed telemetry, verified
            assert acked(good)
            assert not acked(none)
            assert not acked(wrong)
            stats = vehicle.runtime.endpoint.signing.stats
            assert stats.refused_unsigned > 0 and stats.bad_signature > 0
        finally:
            for c in (good, none, wrong):
                c.close()


MAVPROXY = find_mavproxy()


@pytest.mark.e2e
@pytest.mark.skipif(MAVPROXY is None, reason="mavproxy.py (a test dependency) is not installed")
@pytest.mark.parametrize("with_key", [True, False])
def test_mavproxy_signing_key_commands_the_vehicle_and_without_it_cannot(tmp_path, with_key):
    passphrase = "correct-horse-battery-staple"  # MAVProxy takes one word
    with sitl(speedup=5, args=["--signing-key", passphrase]) as vehicle:
        rt = vehicle.runtime
        with MavProxy.start(vehicle.connection, tmp_path / "mavproxy") as mp:
            if with_key:
                mp.send(f"signing key {passphrase}")
                mp.wait_for(r"Detected vehicle 1:1", 30)  # signed telemetry, verified
                mp.wait_for(r"Received \d+ parameters", 60)  # its requests are signed too
                start = len(mp.snapshot())
                mp.send("mode GUIDED")
                mp.wait_for(r"Got COMMAND_ACK: DO_SET_MODE: ACCEPTED", 30, start=start)
                assert rt.vehicle.commander.mode.name == "GUIDED"
                assert rt.endpoint.signing.stats.accepted_signed > 0
            else:
                # an unauthenticated peer gets no telemetry, only the (rate-limited) reason
                mp.wait_for(r"AP: HEARTBEAT refused: unsigned \(signing is on\)", 30)
                start = len(mp.snapshot())
                mp.send("mode GUIDED")
                assert wait_until(lambda: rt.endpoint.signing.stats.refused_unsigned > 5, 30)
                assert not mp.matches(r"Got COMMAND_ACK", start=0)
                assert not mp.matches(r"Detected vehicle", start=0)
                assert rt.vehicle.commander.mode.name != "GUIDED"


def test_mavsdk_binding_has_no_signing_api():
    # "Tested with MAVSDK if its binding allows": MAVSDK 4's Python binding (the native
    # libcmavsdk) offers no signing setup; recorded here so that a binding that gains one
    # turns this test red and the signing e2e test can be extended to it.
    import pkgutil

    plugins = pytest.importorskip("mavsdk.plugins")
    mavsdk = pytest.importorskip("mavsdk")
    names = {m.name for m in pkgutil.iter_modules(plugins.__path__)}
    assert not any("sign" in n for n in names), names
    system = mavsdk.System
    assert not any("sign" in a.lower() for a in dir(system))


def test_sign_frame_and_strip_signature_round_trip():
    frame = Packer(1, 1).pack(mav.MAVLink_heartbeat_message(2, 3, 0, 0, 4, 3))
    signed = sg.sign_frame(frame, KEY, 3, 12345)
    assert len(signed) == len(frame) + 13 and signed[-13] == 3
    assert struct.unpack("<Q", signed[-12:-6] + b"\0\0")[0] == 12345
    assert sg.strip_signature(signed) == frame
    (msg,), errors = parse_datagram(signed)
    assert errors == 0 and msg.get_type() == "HEARTBEAT"


def test_pymavlink_blocks_a_stream_after_a_forgery_and_the_vehicle_does_not():
    """The pymavlink 2.4.x behaviour the vehicle must not inherit, shown on pymavlink itself
    (skipped by a pymavlink that checks the signature first)."""
    receiver = mav.MAVLink(None)
    receiver.signing.secret_key, receiver.signing.timestamp = KEY, NOW_TS
    gcs = _pymavlink(KEY)
    forged = bytearray(_pack(_pymavlink(KEY, ts=NOW_TS + 10**10), _arm()))
    forged[-1] ^= 0xFF
    assert receiver.decode(bytearray(_pack(gcs, _arm()))).get_type() == "COMMAND_LONG"
    with pytest.raises(mav.MAVError):
        receiver.decode(bytearray(forged))
    try:
        receiver.decode(bytearray(_pack(gcs, _arm())))
        pytest.skip("this pymavlink checks the signature before recording the timestamp")
    except mav.MAVError:
        pass  # blocked: the forged timestamp was recorded
    ours = sg.Signing(KEY, NOW_TS)
    gcs = _pymavlink(KEY)
    for frame, want in ((_pack(gcs, _arm()), sg.Verdict.ACCEPTED),
                        (bytes(forged), sg.Verdict.BAD_SIGNATURE),
                        (_pack(gcs, _arm()), sg.Verdict.ACCEPTED)):
        (msg,), _ = parse_datagram(frame)
        assert ours.check(msg) == want
