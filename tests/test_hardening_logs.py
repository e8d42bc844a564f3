"""Issue 11, items 2, 9 (logs) and 10: logs are never overwritten, a log that cannot be written
is announced and refused at arming, log tools stream in bounded memory, crafted logs give one
line or bounded work, fly logs resimulate, and the recorder's memory stays flat.
"""

from __future__ import annotations

import contextlib
import errno
import io
import json
import os
import struct
import subprocess
import sys
import tracemalloc
from pathlib import Path

import pytest

from cvpp_sitl.cli import build_parser, main
from cvpp_sitl.cli.run import build_runtime
from cvpp_sitl.link.dialect import Packer, parse_datagram
from cvpp_sitl.link.dialect import mavlink as mav
from cvpp_sitl.logs import logtools as lt
from cvpp_sitl.logs import recorder as rec

REPO = Path(__file__).resolve().parent.parent
GCS = Packer(255, 190)


def run_cli(*argv) -> tuple[int, str, str]:
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        code = main([str(a) for a in argv])
    return code, out.getvalue(), err.getvalue()


def _runtime(log: Path, *extra: str):
    args = build_parser().parse_args(["run", "--link", "udpin:127.0.0.1:0", "--log", str(log),
                                      "--params", "none", "--speedup", "0", *extra])
    return build_runtime(args)


def _capture(rt) -> list:
    sent: list = []
    rt._send = lambda out: sent.extend(out)
    return sent


def _msgs(sent) -> list:
    return [m for _, d in sent for m in parse_datagram(d)[0]]


def _arm(rt, texts: list | None = None) -> int:
    """Feed an arm command; the COMMAND_ACK result (the STATUSTEXTs sent into ``texts``)."""
    sent = _capture(rt)
    rt.feed(GCS.pack(mav.MAVLink_command_long_message(
        1, 1, mav.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0)), 0)
    (ack,) = [m for m in _msgs(sent) if m.get_type() == "COMMAND_ACK"]
    if texts is not None:
        texts.extend(m.text for m in _msgs(sent) if m.get_type() == "STATUSTEXT")
    return ack.result


@pytest.fixture(scope="module")
def run_log(tmp_path_factory) -> Path:
    """A small `run` log: 3 s simulated, a heartbeat and a PARAM_SET on /mavlink/in."""
    path = tmp_path_factory.mktemp("runlog") / "run.mcap"
    rt = _runtime(path)
    rt.feed(GCS.pack(mav.MAVLink_heartbeat_message(6, 8, 0, 0, 4, 3)), 0)
    for _ in range(250):
        rt.step()
    rt.feed(GCS.pack(mav.MAVLink_param_set_message(1, 1, b"WPNAV_SPEED", 300.0, 9)), 0)
    for _ in range(500):
        rt.step()
    rt.close()
    return path


def rewrite(src: Path, dst: Path, message=None, metadata=None) -> None:
    """Copy an MCAP log: ``message(topic, t_ns, data) -> (t_ns, data)``, ``metadata(name,
    dict) -> dict`` (a small log, read into memory with the scanner)."""
    s = lt.scan(src)
    f = rec.McapFile(dst)
    for sc in s.schemas.values():
        f.add_schema(sc.id, sc.name, sc.encoding, sc.data)
    for ch in s.channels.values():
        f.add_channel(ch.id, ch.schema_id, ch.topic, ch.message_encoding, ch.metadata)
    for name, data in s.metadata:
        f.add_metadata(name, metadata(name, dict(data)) if metadata else data)
    for cid, t, data in s.messages:
        t2, d2 = message(s.channels[cid].topic, t, data) if message else (t, data)
        f.add_message(cid, t2, d2)
    f.finish()


# --- item 2: never overwritten ----------------------------------------------------------------


def test_run_log_naming_an_existing_file_is_refused_and_the_file_kept(tmp_path, capsys):
    old = tmp_path / "flight.mcap"
    old.write_bytes(b"a 27.7 MB flight" * 1000)
    before = old.read_bytes()
    rc = main(["run", "--link", "udpin:127.0.0.1:0", "--params", "none", "--log", str(old),
               "--duration-s", "0.01"])
    err = capsys.readouterr().err
    assert rc == 2 and "never overwritten" in err and len(err.strip().splitlines()) == 1
    assert old.read_bytes() == before


def test_fly_log_naming_an_existing_file_is_refused_and_the_file_kept(tmp_path):
    old = tmp_path / "fly.mcap"
    old.write_bytes(b"x" * 4096)
    code, _, err = run_cli("fly", REPO / "missions" / "square.plan", "--hover-s", "0",
                           "--max-time-s", "1", "--log", old)
    assert code == 2 and "never overwritten" in err
    assert old.read_bytes() == b"x" * 4096


def test_the_writer_never_truncates_an_existing_file(tmp_path):
    old = tmp_path / "x.mcap"
    old.write_bytes(b"keep me")
    r = rec.Recorder(old)
    assert r.error and "exists" in r.error
    r.close()
    assert old.read_bytes() == b"keep me"


# the .tlog written beside the MCAP (issue 13) is a log too: never truncated


def test_the_tlog_writer_never_truncates_an_existing_file(tmp_path):
    from cvpp_sitl.logs.tlog import TlogWriter

    old = tmp_path / "x.tlog"
    old.write_bytes(b"a MAVProxy telemetry log")
    w = TlogWriter(old, start_unix_us=0)
    assert w.error and str(old) in w.error
    w.write(0, b"\xfd" * 20)
    w.close()
    assert old.read_bytes() == b"a MAVProxy telemetry log"


def test_run_log_whose_tlog_exists_is_refused_and_the_tlog_kept(tmp_path, capsys):
    tlog = tmp_path / "flight.tlog"
    tlog.write_bytes(b"yesterday's telemetry" * 100)
    rc = main(["run", "--link", "udpin:127.0.0.1:0", "--params", "none", "--log",
               str(tmp_path / "flight.mcap"), "--duration-s", "0.01"])
    err = capsys.readouterr().err
    assert rc == 2 and "never overwritten" in err and len(err.strip().splitlines()) == 1
    assert tlog.read_bytes() == b"yesterday's telemetry" * 100
    assert not (tmp_path / "flight.mcap").exists()


def test_the_default_log_name_skips_a_name_whose_tlog_exists(tmp_path, monkeypatch):
    import datetime as _dt

    class Frozen(_dt.datetime):
        @classmethod
        def now(cls, tz=None):
            return _dt.datetime(2026, 12, 18, 8, 0, 0, tzinfo=tz)

    monkeypatch.setattr(rec._dt, "datetime", Frozen)
    (tmp_path / "cvpp-sitl-20261218-080000.tlog").write_bytes(b"keep")
    path = rec.default_log_path(tmp_path)
    assert path.name == "cvpp-sitl-20261218-080000-2.mcap"


def test_recover_and_resimulate_never_overwrite_their_output(tmp_path, run_log):
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(run_log.read_bytes()[:-200])
    taken = tmp_path / "taken.mcap"
    taken.write_bytes(b"mine")
    code, _, err = run_cli("log", "recover", cut, "--out", taken)
    assert code == 2 and "exists" in err
    code, _, err = run_cli("replay", run_log, "--resimulate", "--out", taken)
    assert code == 2 and "exists" in err
    assert taken.read_bytes() == b"mine"


# --- item 2: a log that cannot be written -------------------------------------------------------


def _failing_disk(monkeypatch, after_writes: int) -> list:
    """os.write in the recorder fails with ENOSPC after ``after_writes`` calls."""
    calls = []
    real = os.write

    def write(fd, data):
        calls.append(len(data))
        if len(calls) > after_writes:
            raise OSError(errno.ENOSPC, "No space left on device")
        return real(fd, data)

    monkeypatch.setattr(rec.os, "write", write)
    return calls


def test_a_full_disk_is_announced_refuses_arming_and_keeps_what_was_written(tmp_path,
                                                                         monkeypatch):
    # Found: a read-only or full disk only printed a line on the terminal; the vehicle flew on
    # without a log and the ground station was never told.
    log = tmp_path / "full.mcap"
    rt = _runtime(log)
    _failing_disk(monkeypatch, after_writes=20)
    sent = _capture(rt)
    for _ in range(1500):  # 6 s simulated: the disk fills after about 2 s
        rt.step()
    texts = [m.text for m in _msgs(sent) if m.get_type() == "STATUSTEXT"]
    failed = [t for t in texts if t.startswith("Logging failed")]
    assert len(failed) == 1, texts  # said once
    assert rt.recorder.error and "No space left" in rt.recorder.error
    assert _arm(rt) == mav.MAV_RESULT_DENIED
    assert rt.vehicle.prearm_failure() == "Logging failed"
    monkeypatch.undo()
    rt.close()
    # what was written stays recoverable
    result = lt.recover(log, tmp_path / "full.recovered.mcap")
    assert result.written and result.message_count > 1000
    assert lt.scan(result.out_path).complete


@pytest.mark.parametrize(("arming_check", "result"), [(1, mav.MAV_RESULT_DENIED),
                                                      (1024, mav.MAV_RESULT_DENIED),
                                                      (0, mav.MAV_RESULT_ACCEPTED),
                                                      (2, mav.MAV_RESULT_ACCEPTED)])
def test_the_logging_check_is_waived_by_arming_check(tmp_path, arming_check, result):
    blocked = tmp_path / "a-file"
    blocked.write_text("")
    rt = _runtime(blocked / "cannot.mcap", "--param", f"ARMING_CHECK={arming_check}")
    assert rt.recorder.error  # the folder is a file: nothing can be written
    sent = _capture(rt)
    rt.step()
    assert any(m.get_type() == "STATUSTEXT" and m.text.startswith("Logging failed")
               for m in _msgs(sent))
    for _ in range(2 * rt.vehicle.sim.control_hz):  # 2 s: past the EKF's alignment (issue 10)
        rt.step()
    texts: list[str] = []
    assert _arm(rt, texts) == result
    refusals = [t for t in texts if t.startswith("PreArm")]
    assert refusals == (["PreArm: Logging failed"] if result == mav.MAV_RESULT_DENIED else [])


# --- item 10: memory flat -----------------------------------------------------------------------


def test_the_writer_memory_does_not_grow_with_the_number_of_chunks(tmp_path):
    # Found: a 30-minute flight grew RSS by ~0.6 MB per simulated minute: the chunk index of
    # every 100 ms chunk stayed in memory until the file was closed.
    f = rec.McapFile(tmp_path / "many.mcap", compression="none")
    f.add_schema(1, "s", "jsonschema", b"{}")
    f.add_channel(1, 1, "/a", "json")
    f.add_channel(2, 1, "/b", "json")

    def chunks(n: int, t0: int) -> None:
        for i in range(n):
            f.add_message(1, (t0 + i) * 1000, b"{}")
            f.add_message(2, (t0 + i) * 1000, b"{}")
            f.flush_chunk()

    tracemalloc.start()
    try:
        chunks(500, 0)
        before = tracemalloc.get_traced_memory()[0]
        chunks(5000, 500)
        grown = tracemalloc.get_traced_memory()[0] - before
    finally:
        tracemalloc.stop()
    f.finish()
    assert grown < 50_000, grown  # was ~250 bytes per chunk: 1.2 MB here
    s = lt.scan(tmp_path / "many.mcap")
    assert s.complete and s.chunk_count == 5500 and s.counts == {1: 5500, 2: 5500}
    from mcap.reader import make_reader

    with open(tmp_path / "many.mcap", "rb") as fh:
        summary = make_reader(fh).get_summary()
    assert len(summary.chunk_indexes) == 5500  # mcap's own reader reads the streamed summary


# --- item 9: log tools in bounded memory ----------------------------------------------------------


def _synthetic_log(path: Path, seconds: int) -> None:
    """A log of ``seconds`` of 1 kHz /plant/state, 250 Hz /setpoint and some JSON topics."""
    r = rec.Recorder(path, {"synthetic": True}, compression="lz4")
    st, sp, ev = r.topic("/plant/state"), r.topic("/setpoint"), r.topic("/mission/event")
    n_state = len(st.field_names)
    n_sp = len(sp.field_names)
    for k in range(seconds * 1000):
        x = k * 1e-3
        vals = [x + i for i in range(n_state)]
        vals[-2:] = [False, 0]
        r.write(st, k * 1000, vals)
        if k % 4 == 0:
            r.write(sp, k * 1000, [x] * (n_sp - 2) + [0, 0])
        if k % 1000 == 0:
            r.write(ev, k * 1000, {"event": "ITEM_REACHED", "seq": 1})
    r.close()


def _peak_rss_kb(*argv: str) -> int:
    """Peak resident memory [kB] of ``cvpp-sitl ARGV`` in a fresh process (VmHWM: ru_maxrss
    would carry the parent's peak over the exec)."""
    code = ("import re, sys; from cvpp_sitl.cli import main; rc = main(sys.argv[1:]); "
            "hwm = re.search(r'VmHWM:\\s+(\\d+)', open('/proc/self/status').read()).group(1); "
            "print('PEAK', hwm); sys.exit(rc)")
    out = subprocess.run([sys.executable, "-c", code, *argv], capture_output=True, text=True,
                         timeout=600, cwd=REPO)
    assert out.returncode == 0, out.stderr
    return int(out.stdout.rsplit("PEAK", 1)[1])


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="/proc/self/status (Linux)")
def test_log_info_and_recover_memory_does_not_grow_with_the_file(tmp_path):
    # Found: log info and log recover took ~3x the file size in memory (1.6 GB for 485 MB).
    sizes, peaks = {}, {}
    for name, seconds in (("small", 20), ("large", 200)):
        path = tmp_path / f"{name}.mcap"
        _synthetic_log(path, seconds)
        cut = tmp_path / f"{name}-cut.mcap"
        cut.write_bytes(path.read_bytes()[:-300])  # no footer: needs recovery
        sizes[name] = path.stat().st_size
        peaks[name] = (_peak_rss_kb("log", "info", str(path)),
                       _peak_rss_kb("log", "recover", str(cut), "--out",
                                    str(tmp_path / f"{name}-rec.mcap")))
    assert sizes["large"] > 9 * sizes["small"] and sizes["large"] > 20e6, sizes
    for i, tool in enumerate(("info", "recover")):
        grown_kb = peaks["large"][i] - peaks["small"][i]
        file_kb = (sizes["large"] - sizes["small"]) / 1024
        assert grown_kb < 0.25 * file_kb, (tool, grown_kb, file_kb, peaks, sizes)


# --- item 9: crafted logs -------------------------------------------------------------------------


def test_a_state_at_t_1e18_ns_does_not_hang_replay_resimulate(tmp_path, run_log):
    # Found: a well-formed log with one /plant/state at t = 1e18 ns made replay --resimulate
    # step for ever. Run as a subprocess with a deadline (a hang fails, never a timing).
    crafted = tmp_path / "far.mcap"
    last = max(t for cid, t, _ in lt.scan(run_log, ["/plant/state"]).messages)
    edited = []

    def message(topic, t, data):
        if topic == "/plant/state" and t == last:  # the last state, at t = 1e18 ns
            edited.append(t)
            return 10**18, data
        return t, data

    rewrite(run_log, crafted, message=message)
    assert edited
    out = subprocess.run([sys.executable, "-m", "cvpp_sitl", "replay", str(crafted),
                          "--resimulate"], capture_output=True, text=True, timeout=120, cwd=REPO)
    assert out.returncode == 2, out.stdout + out.stderr
    assert "Traceback" not in out.stderr and len(out.stderr.strip().splitlines()) == 1
    assert "crafted" in out.stderr or "damaged" in out.stderr


@pytest.mark.parametrize(
    "changes",
    [{"telemetry_hz": "0"}, {"duration_s": "1e308"}, {"speedup": "1e308"}, {"speedup": "nan"},
     {"seed": "-1"}, {"seed": "1e400"}, {"home": "nan,0,0"}, {"home": "1,2"}, {"sysid": "0"},
     {"stuck_prop": "9"}, {"stuck_prop": "1", "stuck_angle_rad": "1e39"}, {"omega0": "1e39"},
     {"auto_start_s": "1e308"}, {"mission": "m.plan", "mission_text": "{not json"}],
)
def test_crafted_run_config_metadata_is_one_line(tmp_path, run_log, changes):
    # Found: ZeroDivisionError and OverflowError tracebacks.
    crafted = tmp_path / "meta.mcap"

    def metadata(name, data):
        if name == "run_config":
            data.update(changes)
        return data

    rewrite(run_log, crafted, metadata=metadata)
    code, out, err = run_cli("replay", crafted, "--resimulate")
    assert code == 2, out + err
    assert "Traceback" not in err and len(err.strip().splitlines()) == 1, err


def _patch_record(data: bytearray, opcode: int, patch) -> bool:
    """Apply ``patch(data, body_start, length)`` to the first top-level record of ``opcode``."""
    pos = 8
    while pos + 9 <= len(data):
        op, length = struct.unpack_from("<BQ", data, pos)
        if op == opcode:
            patch(data, pos + 9, length)
            return True
        pos += 9 + length
    return False


def test_crafted_records_give_a_problem_not_a_crash_or_memory_blowup(tmp_path, run_log):
    base = bytearray(run_log.read_bytes())
    cases = {}
    # a chunk claiming 2**40 bytes uncompressed (a decompression bomb)
    bomb = bytearray(base)
    assert _patch_record(bomb, rec.OP_CHUNK,
                         lambda d, b, n: struct.pack_into("<Q", d, b + 16, 1 << 40))
    cases["bomb"] = bomb
    # a record of 2**62 bytes
    huge = bytearray(base)
    huge[8:17] = struct.pack("<BQ", rec.OP_METADATA, 1 << 62)
    cases["huge"] = huge
    # a deeply nested JSON /mavlink/in message (json.loads' RecursionError)
    deep = tmp_path / "deep.mcap"
    rewrite(run_log, deep, message=lambda topic, t, d: (
        t, b"[" * 100_000 + b"]" * 100_000 if topic == "/mavlink/in" else d))
    cases["deep"] = bytearray(deep.read_bytes())
    for name, data in cases.items():
        path = tmp_path / f"{name}.mcap"
        path.write_bytes(bytes(data))
        info = lt.summarize(path)  # never raises for a file that starts as MCAP
        if name != "deep":
            assert info["problem"], name
        for argv in (("log", "info", path), ("log", "export", path, "--out", tmp_path / name),
                     ("replay", path, "--resimulate"),
                     ("log", "recover", path, "--out", tmp_path / f"{name}-rec.mcap")):
            code, out, err = run_cli(*argv)
            assert "Traceback" not in err, (name, argv, err)
            assert code in (0, 1, 2), (name, argv, code)
            if code == 2:
                assert len(err.strip().splitlines()) == 1, (name, argv, err)


def test_byte_flips_anywhere_give_a_problem_or_a_one_line_error(tmp_path, run_log):
    import random

    base = run_log.read_bytes()
    rng = random.Random(11)
    for i in range(60):
        data = bytearray(base)
        for _ in range(rng.choice([1, 3, 20])):
            data[rng.randrange(8, len(data))] = rng.randrange(256)
        path = tmp_path / f"flip{i}.mcap"
        path.write_bytes(bytes(data))
        for argv in (("log", "info", path, "--json"),
                     ("log", "recover", path, "--out", tmp_path / f"flip{i}-rec.mcap")):
            code, out, err = run_cli(*argv)
            assert code in (0, 2) and "Traceback" not in err, (i, argv, err)
            if code == 0 and argv[1] == "info":
                json.loads(out)


# --- item 9: replay --resimulate on fly logs ------------------------------------------------------


@pytest.mark.parametrize("world", [
    ["--noise", "--fault-knowledge", "oracle"],  # the paper's sensors and instant knowledge
    # the default world (IMU, GPS, baro, mag, EKF) with issue 10's wind and mismatch: the log
    # records them too (the sensors name once failed as "could not convert string to float");
    # the fault mid-flight, for the onboard detector to find (from the start, the pre-flight
    # sweep would refuse to arm)
    ["--wind", "3,90", "--turbulence", "light", "--mismatch", "mass=1.05", "--fault-at-s", "10"],
], ids=["paper", "default-world-wind-mismatch"])
def test_replay_resimulate_works_on_fly_logs(tmp_path, world):
    # Found: only `run` logs carried what a resimulation needs.
    log = tmp_path / "fly.mcap"
    code, out, err = run_cli("fly", REPO / "missions" / "square.plan", "--stuck-prop", "1",
                             "--stuck-angle", "0.18", "--hover-s", "0", *world, "--log", log,
                             "--json")
    assert code == 0, err
    code, out, err = run_cli("replay", log, "--resimulate", "--topic", "state", "--json")
    assert code == 0, out + err
    result = json.loads(out)
    assert result["identical"] is True
    assert result["topics"]["/plant/state"]["original_messages"] > 10_000
