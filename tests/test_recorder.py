"""Flight recorder: MCAP round trip, schemas, flush policy, crash recovery, failures, CLI."""

from __future__ import annotations

import argparse
import errno
import json
import logging
import os
import random
import re
import shutil
import signal
import struct
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap.stream_reader import StreamReader

from cvpp_sitl.cli import log as clilog
from cvpp_sitl.logs import logtools
from cvpp_sitl.logs import recorder as recmod
from cvpp_sitl.logs.recorder import CATALOGUE, Field, NullRecorder, Recorder, TopicSpec

CDR_TOPICS = [t for t in CATALOGUE.values() if t.encoding == "cdr"]
HEARTBEAT = bytes.fromhex("fd0900000a010100000000000000020351040377b6")  # sysid 1 compid 1 seq 10


def sample(spec: TopicSpec, rng: np.random.Generator) -> tuple:
    """Random values for a CDR topic, one per scalar, of the right Python type."""
    out: list = []
    for f in spec.fields:
        for _ in range(f.count):
            if f.type == "bool":
                out.append(bool(rng.integers(2)))
            elif "int" in f.type:
                out.append(int(rng.integers(0, 5)))
            else:
                out.append(float(rng.normal(scale=10.0)))
    return tuple(out)


def flatten(spec: TopicSpec, decoded: dict) -> tuple:
    out: list = []
    for f in spec.fields:
        v = decoded[f.name]
        out.extend(v if f.count > 1 else [v])
    return tuple(out)


def cli(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(prog="cvpp-sitl")
    clilog.add_parser(parser.add_subparsers(dest="command"))
    args = parser.parse_args(argv)
    return args.func(args)


@pytest.fixture
def written(tmp_path: Path) -> tuple[Path, dict[str, list]]:
    """A closed log with N messages on every catalogue topic; returns (path, what was written)."""
    rng = np.random.default_rng(5)
    path = tmp_path / "run.mcap"
    sent: dict[str, list] = {name: [] for name in CATALOGUE}
    rec = Recorder(path, {"seed": 5, "params": {"mass_kg": 1.0}, "command_line": "fly x.plan"})
    rec.attach("square.plan", b'{"fileType": "Plan"}', "application/json")
    topics = {s.name: rec.topic(s.name) for s in CDR_TOPICS}
    for k in range(300):
        now_us = k * 1000
        for spec in CDR_TOPICS:
            values = sample(spec, rng)
            rec.write(topics[spec.name], now_us, values)
            sent[spec.name].append((now_us, values))
        if k % 10 == 0:
            jsons = {
                "/mission/items": {"source": "x.plan", "items": [{"seq": 0, "command": 16}]},
                "/mission/event": {"event": "reached", "seq": k, "text": "wp"},
                "/fault": {"event": "inject", "prop": 1 + k % 4, "angle_rad": 0.1, "source": "t"},
                "/params": {"event": "change", "name": "SIM_OMEGA0", "value": 700.0 + k,
                            "source": "PARAM_SET"},
                "/montecarlo/trial": {"trial": k, "roll0_rad": 0.1, "pitch0_rad": -0.2,
                                      "success": k % 20 != 0},
                "/fdi/event": {"event": "isolated", "prop": 2, "angle_rad": 0.12,
                               "t_first_us": now_us, "since_first_s": 0.03},
            }
            for name, value in jsons.items():
                rec.write(rec.topic(name), now_us, value)
                sent[name].append((now_us, value))
            decoded = {"mavpackettype": "HEARTBEAT", "type": 2, "custom_mode": k}
            for direction in ("in", "out"):
                rec.write_raw_mavlink(
                    direction, "udpout:127.0.0.1:14550", now_us, HEARTBEAT, decoded
                )
                sent[f"/mavlink/{direction}"].append((now_us, decoded))
            rec.write_pose(now_us, (k * 0.1, 2.0, 3.0), (1.0, 0.0, 0.0, 0.0), 47.0, 8.0, 500.0)
            for name in ("/tf", "/pose", "/gps"):
                sent[name].append((now_us, None))
            rec.log_text(now_us, f"step {k}", "warning")
            sent["/log"].append((now_us, f"step {k}"))
    rec.close()
    return path, sent


def test_round_trip_exact(written: tuple[Path, dict[str, list]]) -> None:
    path, sent = written
    got: dict[str, list] = {}
    for msg in logtools.read_log(path):
        got.setdefault(msg.topic, []).append((msg.now_us, msg.data))
    assert set(got) == set(CATALOGUE)
    for spec in CDR_TOPICS:
        back = [(t, flatten(spec, d)) for t, d in got[spec.name]]
        assert back == sent[spec.name], spec.name
    for name in ("/mission/items", "/mission/event", "/fault", "/params", "/montecarlo/trial"):
        assert got[name] == sent[name]
    for direction in ("in", "out"):
        msgs = got[f"/mavlink/{direction}"]
        assert len(msgs) == 30
        for (t, m), (t_sent, decoded) in zip(msgs, sent[f"/mavlink/{direction}"], strict=True):
            assert t == t_sent
            assert recmod.base64.b64decode(m["raw"]) == HEARTBEAT
            assert (m["msg_id"], m["sysid"], m["compid"], m["seq"]) == (0, 1, 1, 10)
            assert m["name"] == "HEARTBEAT"
            assert m["fields"] == {k: v for k, v in decoded.items() if k != "mavpackettype"}
    tf = got["/tf"][3][1]
    assert tf["parent_frame_id"] == "world" and tf["child_frame_id"] == "base_link"
    assert tf["translation"] == {"x": 3.0, "y": 2.0, "z": 3.0}
    assert tf["rotation"] == {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}
    assert tf["timestamp"] == {"sec": 0, "nsec": 30_000_000}
    assert got["/gps"][0][1]["latitude"] == 47.0
    assert [m["message"] for _, m in got["/log"]] == [m for _, m in sent["/log"]]


def test_mcap_library_reads_file_and_summary(written: tuple[Path, dict[str, list]]) -> None:
    path, sent = written
    with path.open("rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary is not None
        stats = summary.statistics
        by_topic = {c.topic: c for c in summary.channels.values()}
        assert set(by_topic) == set(CATALOGUE)
        for name, msgs in sent.items():
            assert stats.channel_message_counts[by_topic[name].id] == len(msgs), name
        assert stats.message_count == sum(len(m) for m in sent.values())
        assert stats.message_start_time == 0 and stats.message_end_time == 299_000_000
        assert stats.chunk_count == len(summary.chunk_indexes) >= 3
        for name, channel in by_topic.items():
            schema = summary.schemas[channel.schema_id]
            spec = CATALOGUE[name]
            assert schema.name == spec.schema_name
            if spec.encoding == "cdr":
                assert (schema.encoding, channel.message_encoding) == ("ros2msg", "cdr")
            else:
                assert (schema.encoding, channel.message_encoding) == ("jsonschema", "json")
                assert json.loads(schema.data)["type"] == "object"
        count = 0
        last = -1
        for _, _channel, message in reader.iter_messages():
            assert message.log_time >= last  # the indexed reader yields in log-time order
            last = message.log_time
            count += 1
        assert count == stats.message_count
        (attachment,) = list(reader.iter_attachments())
        assert attachment.name == "square.plan" and attachment.data == b'{"fileType": "Plan"}'
        (meta,) = list(reader.iter_metadata())
        assert meta.name == "cvpp_sitl"
        assert meta.metadata["seed"] == "5" and meta.metadata["command_line"] == "fly x.plan"
        assert json.loads(meta.metadata["params"]) == {"mass_kg": 1.0}
        assert "wall_clock_start_utc" in meta.metadata and "cvpp_sitl_version" in meta.metadata
    # every CRC (chunks, attachment, data section) checks out in mcap's stream reader
    with path.open("rb") as f:
        records = list(StreamReader(f, validate_crcs=True).records)
    assert type(records[-1]).__name__ == "Footer"


def test_indexes_point_at_the_right_records(written: tuple[Path, dict[str, list]]) -> None:
    """Chunk indexes and message indexes (what Foxglove's indexed reader seeks with) address
    the records they describe."""
    import lz4.frame

    path, _ = written
    data = path.read_bytes()
    with path.open("rb") as f:
        summary = make_reader(f).get_summary()
    checked = 0
    for ci in summary.chunk_indexes:
        opcode, length = struct.unpack_from("<BQ", data, ci.chunk_start_offset)
        assert opcode == 0x06 and 9 + length == ci.chunk_length
        with path.open("rb") as f:
            f.seek(ci.chunk_start_offset)
            chunk = next(iter(StreamReader(f, skip_magic=True, emit_chunks=True).records))
        assert chunk.compression == ci.compression == "lz4"
        raw = lz4.frame.decompress(chunk.data)
        assert len(raw) == ci.uncompressed_size
        for channel_id, offset in ci.message_index_offsets.items():
            opcode, _, ch, records_len = struct.unpack_from("<BQHI", data, offset)
            assert opcode == 0x07 and ch == channel_id
            pairs = struct.unpack_from(f"<{records_len // 8}Q", data, offset + 15)
            times = pairs[0::2]
            assert list(times) == sorted(times)
            for log_time, rel in zip(pairs[0::2], pairs[1::2], strict=True):
                op, _, msg_ch, _, msg_time = struct.unpack_from("<BQHIQ", raw, rel)
                assert (op, msg_ch, msg_time) == (0x05, channel_id, log_time)
                assert ci.message_start_time <= log_time <= ci.message_end_time
                checked += 1
    assert checked == summary.statistics.message_count


def test_cdr_bytes_match_a_hand_written_layout(written: tuple[Path, dict[str, list]]) -> None:
    """Plant state decoded with a format written out by hand, not derived from the catalogue:
    CDR little-endian header, 22 float64 (8-aligned from offset 0), bool, uint8."""
    path, sent = written
    with path.open("rb") as f:
        reader = make_reader(f)
        data = [m.data for _, _, m in reader.iter_messages(topics=["/plant/state"])]
    assert all(d[:4] == b"\x00\x01\x00\x00" for d in data)
    values = [struct.unpack("<4x22d?B", d) for d in data]
    assert values == [v for _, v in sent["/plant/state"]]


def test_cdr_layout_pads_like_cdr() -> None:
    layout = recmod.cdr_layout(
        [
            Field("a", "uint8"),
            Field("b", "float64"),
            Field("c", "uint16"),
            Field("d", "uint32"),
            Field("e", "bool", 3),
            Field("f", "float32"),
        ]
    )
    assert layout.offsets == (0, 8, 16, 20, 24, 28)
    assert layout.size == 32
    assert struct.calcsize(layout.fmt) == 32


def test_schema_text_parses_back_to_the_catalogue() -> None:
    for spec in CDR_TOPICS:
        text = spec.schema_bytes().decode()
        fields = logtools.parse_ros2msg(text)
        assert fields is not None
        assert [(f.name, f.type, f.count) for f in fields] == [
            (f.name, f.type, f.count) for f in spec.fields
        ]
        for f, offset in zip(spec.fields, spec.layout.offsets, strict=True):
            assert offset % recmod.PRIMITIVES[f.type][1] == 0
    assert logtools.parse_ros2msg("string frame_id\nfloat64 x\n") is None  # not flat


def test_json_messages_validate_against_their_schemas(
    written: tuple[Path, dict[str, list]],
) -> None:
    path, _ = written
    checked = set()
    for msg in logtools.read_log(path):
        spec = CATALOGUE[msg.topic]
        if spec.encoding == "json":
            assert recmod.check_message(spec, msg.data) == [], msg.topic
            checked.add(msg.topic)
    assert checked == {t.name for t in CATALOGUE.values() if t.encoding == "json"}


def test_schema_checker_can_fail() -> None:
    fault = CATALOGUE["/fault"]
    assert recmod.check_message(fault, {"event": "inject", "prop": 2}) == []
    assert recmod.check_message(fault, {"event": "explode", "prop": 2})
    assert recmod.check_message(fault, {"event": "inject"})  # prop missing
    assert recmod.check_message(fault, {"event": "inject", "prop": 7})  # above maximum
    assert recmod.check_message(fault, {"event": "inject", "prop": "1"})  # wrong type
    tf = CATALOGUE["/tf"]
    assert recmod.check_message(tf, {"timestamp": {"sec": 0, "nsec": 0}})  # incomplete
    params = CATALOGUE["/params"]
    assert recmod.check_message(params, {"event": "change", "name": "X", "value": float("nan")})
    assert recmod.check_message(params, {"name": "X", "value": 1.0})  # event missing
    assert recmod.check_message(CATALOGUE["/plant/state"], (1.0, 2.0))


def test_nan_and_bytes_in_decoded_mavlink_become_valid_json(tmp_path: Path) -> None:
    path = tmp_path / "nan.mcap"
    with Recorder(path) as rec:
        rec.write_raw_mavlink(
            "in",
            "udpin:127.0.0.1:14551",
            5,
            b"\x01\x02garbage",
            {
                "mavpackettype": "COMMAND_LONG",
                "param1": float("nan"),
                "blob": b"\xff\x00",
                "arr": np.array([1.5, 2.5]),
            },
        )
        rec.write_pose(7, (float("nan"), 0.0, 0.0), (1.0, 0.0, 0.0, 0.0))  # skipped
    (msg,) = list(logtools.read_log(path))
    assert msg.topic == "/mavlink/in" and msg.now_us == 5
    assert msg.data["msg_id"] == -1  # not a MAVLink frame
    assert msg.data["fields"] == {"param1": None, "blob": "/wA=", "arr": [1.5, 2.5]}


def test_write_accepts_dicts_numpy_and_float_integers(tmp_path: Path) -> None:
    path = tmp_path / "kinds.mcap"
    rec = Recorder(path)
    timing = rec.topic("/loop/timing")
    rec.write(
        timing, 0, {"step_wall_us": 5.0, "lag_us": 0.0, "realtime_factor": 60.0, "overruns": 3}
    )
    rec.write(timing, 1000, np.array([6.0, 1.0, 55.0, 4.0]))  # overruns as a float64
    setpoint = rec.topic("/setpoint")
    rec.write(setpoint, 1000, np.arange(9.0))
    with pytest.raises(ValueError, match="expected 4 values"):
        rec.write(timing, 2000, (1.0, 2.0))
    with pytest.raises(ValueError, match="needs an integer"):
        rec.write(timing, 2000, (1.0, 2.0, 3.0, 4.5))
    with pytest.raises(ValueError, match="unknown topic"):
        rec.topic("/no/such/topic")
    rec.write(timing, 3000, (7.0, 0.0, 50.0, 5))
    rec.close()
    got = [(m.now_us, m.data) for m in logtools.read_log(path, ["/loop/timing"])]
    assert [(t, d["overruns"]) for t, d in got] == [(0, 3), (1000, 4), (3000, 5)]
    (sp,) = list(logtools.read_log(path, ["/setpoint"]))
    assert sp.data["pos_enu_m"] == (0.0, 1.0, 2.0) and sp.data["yaw_rad"] == 6.0
    assert logtools.scan(path).complete  # the rejected writes left no trace in the index


def test_custom_topic_can_be_registered(tmp_path: Path) -> None:
    spec = TopicSpec(
        "/extra/wind",
        "cvpp_sitl/msg/Wind",
        "cdr",
        "wind",
        (Field("wind_enu_m_s", "float64", 3), Field("gust", "bool")),
    )
    path = tmp_path / "custom.mcap"
    with Recorder(path) as rec:
        topic = rec.register(spec)
        assert rec.register(spec) is topic
        rec.write(topic, 10, (1.0, 2.0, 3.0, True))
    (msg,) = list(logtools.read_log(path))
    assert msg.data == {"wind_enu_m_s": (1.0, 2.0, 3.0), "gust": True}


def _write_state_steps(rec: Recorder, first: int, last: int) -> None:
    state = rec.topic("/plant/state")
    event = rec.topic("/mission/event")
    n = len(state.field_names)
    for k in range(first, last):
        rec.write(state, k * 1000, (k * 1e-3,) * (n - 2) + (False, 0))
        if k % 50 == 0:
            rec.write(event, k * 1000, {"event": "tick", "seq": k})


def _check_recovered_prefix(path: Path, written_until_us: int, interval_us: int) -> int:
    """Recover ``path``; assert the state messages are exactly 0, 1 ms, ... with at most
    ``interval_us`` lost before ``written_until_us``. Returns the recovered end [us]."""
    info = logtools.summarize(path)
    assert info["needs_recovery"] and not info["complete"]
    result = logtools.recover(path, path.with_suffix(".fixed.mcap"))
    assert result.written
    fixed = logtools.open_log(result.out_path)
    assert fixed.scan.complete
    state = fixed.arrays("/plant/state")
    assert state is not None
    times = state["now_us"]
    assert np.array_equal(times, np.arange(len(times)) * 1000)  # a gap-free prefix
    assert np.array_equal(state["pos_enu_m"][:, 0], np.arange(len(times)) * 1e-3)
    end_us = int(times[-1])
    assert written_until_us - interval_us < end_us <= written_until_us
    with result.out_path.open("rb") as f:
        assert make_reader(f).get_summary().statistics.message_count == result.message_count
    return end_us


def test_flush_policy_bounds_loss_without_close(tmp_path: Path) -> None:
    path = tmp_path / "live.mcap"
    rec = Recorder(path, flush_interval_us=100_000)
    stops = [1000, 1037, 1100, 1199, 1234, 1500]
    k = 0
    for i, stop in enumerate(stops):
        _write_state_steps(rec, k, stop + 1)
        k = stop + 1
        snapshot = tmp_path / f"snap{i}.mcap"
        shutil.copyfile(path, snapshot)  # the file as a crash right now would leave it
        end_us = _check_recovered_prefix(snapshot, stop * 1000, 100_000)
        assert stop * 1000 - end_us < 100_000
    rec.close()
    assert logtools.scan(path).complete


def test_every_truncation_point_scans_and_recovers_a_prefix(tmp_path: Path) -> None:
    path = tmp_path / "small.mcap"
    with Recorder(path, flush_interval_us=20_000) as rec:
        rec.attach("m.plan", b"x" * 100, "text/plain")
        _write_state_steps(rec, 0, 200)
    data = path.read_bytes()
    full = logtools.scan(path).counts
    rng = random.Random(3)
    cuts = sorted(rng.sample(range(9, len(data) - 1), 60)) + [len(data) - 1]
    for cut in cuts:
        part = tmp_path / "cut.mcap"
        part.write_bytes(data[:cut])
        s = logtools.scan(part)
        assert not s.complete and s.problem
        for cid, n in s.counts.items():
            assert n <= full[cid]
    part.write_bytes(data[: len(data) // 2])
    result = logtools.recover(part, tmp_path / "half.mcap")
    assert logtools.scan(result.out_path).complete


SIGKILL_WRITER = """
import os, struct, sys, time
from cvpp_sitl.logs.recorder import Recorder
rec = Recorder(sys.argv[1], {"test": "sigkill"})
fd = os.open(sys.argv[2], os.O_RDWR | os.O_CREAT, 0o644)
state, event = rec.topic("/plant/state"), rec.topic("/mission/event")
n = len(state.field_names)
for k in range(10**8):
    rec.write(state, k * 1000, (k * 1e-3,) * (n - 2) + (False, 0))
    if k % 50 == 0:
        rec.write(event, k * 1000, {"event": "tick", "seq": k})
    os.pwrite(fd, struct.pack("<q", k * 1000), 0)  # progress, survives the kill
    if k % 10 == 0:
        time.sleep(0.0002)
"""


def test_sigkill_loses_at_most_one_flush_interval(tmp_path: Path) -> None:
    script = tmp_path / "writer.py"
    script.write_text(SIGKILL_WRITER)
    rng = random.Random(11)
    for run in range(3):
        log, progress = tmp_path / f"kill{run}.mcap", tmp_path / f"progress{run}"
        proc = subprocess.Popen(
            [sys.executable, str(script), str(log), str(progress)], stderr=subprocess.PIPE
        )
        try:
            deadline = time.monotonic() + 60.0
            while True:  # wait for 0.2 s of simulated time, then kill at a random moment
                assert proc.poll() is None, proc.stderr.read().decode()
                if progress.exists() and progress.stat().st_size == 8:
                    if struct.unpack("<q", progress.read_bytes())[0] >= 200_000:
                        break
                assert time.monotonic() < deadline, "writer made no progress"
                time.sleep(0.01)
            time.sleep(rng.uniform(0.0, 0.3))
            proc.send_signal(signal.SIGKILL)
            proc.wait(timeout=10)
        finally:
            if proc.poll() is None:
                proc.kill()
            proc.wait()
            proc.stderr.close()
        assert proc.returncode == -signal.SIGKILL
        (last_us,) = struct.unpack("<q", progress.read_bytes())
        assert "needs recovery" in logtools.format_info(logtools.summarize(log))
        _check_recovered_prefix(log, last_us + 1000, 100_000 + 1000)


def test_unwritable_path_warns_once_and_never_raises(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    blocker = tmp_path / "not_a_dir"
    blocker.write_text("x")
    caplog.set_level(logging.WARNING, logger="cvpp_sitl.recorder")
    rec = Recorder(blocker / "run.mcap", {"seed": 1})
    assert not rec.ok and "not_a_dir" in rec.error
    _write_state_steps(rec, 0, 500)
    rec.write_raw_mavlink("out", "x", 0, HEARTBEAT)
    rec.write_pose(0, (0, 0, 0), (1, 0, 0, 0), 1, 2, 3)
    rec.attach("a", b"b")
    rec.flush()
    rec.close()
    rec.close()
    warnings = [r for r in caplog.records if r.name == "cvpp_sitl.recorder"]
    assert len(warnings) == 1
    assert "flight recorder stopped" in warnings[0].getMessage()


def test_disk_full_mid_run_stops_recording_only(
    tmp_path: Path, caplog: pytest.LogCaptureFixture, monkeypatch: pytest.MonkeyPatch
) -> None:
    caplog.set_level(logging.WARNING, logger="cvpp_sitl.recorder")
    path = tmp_path / "full.mcap"
    rec = Recorder(path)
    _write_state_steps(rec, 0, 500)
    real_write = os.write

    def full_after_some_bytes(fd: int, data: bytes) -> int:
        real_write(fd, bytes(data)[: len(data) // 3])  # a partial record, as a full disk does
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(recmod.os, "write", full_after_some_bytes)
    _write_state_steps(rec, 500, 3000)
    rec.close()
    monkeypatch.undo()
    assert not rec.ok and "No space left on device" in rec.error
    assert len([r for r in caplog.records if r.name == "cvpp_sitl.recorder"]) == 1
    end_us = _check_recovered_prefix(path, 500_000, 200_000)
    assert end_us >= 400_000


@pytest.mark.skipif(not os.path.exists("/dev/full"), reason="needs /dev/full")
def test_dev_full_is_reported(caplog: pytest.LogCaptureFixture) -> None:
    caplog.set_level(logging.WARNING, logger="cvpp_sitl.recorder")
    rec = Recorder("/dev/full")
    _write_state_steps(rec, 0, 300)
    rec.close()
    assert not rec.ok and "No space left" in rec.error
    assert len([r for r in caplog.records if r.name == "cvpp_sitl.recorder"]) == 1


def test_null_recorder_has_the_same_api(tmp_path: Path) -> None:
    public = {n for n in dir(Recorder) if not n.startswith("_")}
    assert public <= set(dir(NullRecorder))
    rec = NullRecorder(tmp_path / "never.mcap", {"seed": 1})
    topic = rec.topic("/plant/state")
    assert topic.field_names == CATALOGUE["/plant/state"].flat_names
    rec.write(topic, 0, (0.0,) * 24)
    rec.write_raw_mavlink("in", "x", 0, HEARTBEAT, {})
    rec.write_pose(0, (0, 0, 0), (1, 0, 0, 0))
    rec.log_text(0, "x")
    rec.attach("a", b"b")
    rec.add_metadata("m", {})
    rec.flush()
    rec.close()
    assert not list(tmp_path.iterdir())


def _synthetic_flight(path: Path) -> None:
    """20 s at 1 kHz: a constant 5 cm x offset from the setpoint, a fault at 5 s with r = 0.1."""
    with Recorder(path, {"seed": 7}) as rec:
        state, sp, rs = (
            rec.topic("/plant/state"),
            rec.topic("/setpoint"),
            rec.topic("/analysis/r_star"),
        )
        rec.write(
            rec.topic("/mission/items"),
            0,
            {"source": "sq.plan", "items": [{"seq": i, "command": 16} for i in range(5)]},
        )
        for k in range(20_001):
            now_us, stuck = k * 1000, int(k >= 5000)
            x, y = np.cos(k * 3e-4) * 5, np.sin(k * 3e-4) * 5
            rec.write(
                state,
                now_us,
                (
                    x,
                    y,
                    2.0,
                    0,
                    0,
                    0,
                    1,
                    0,
                    0,
                    0,
                    0,
                    0,
                    0,
                    0,
                    0,
                    0.1 * stuck,
                    0.1,
                    0.1,
                    0.1,
                    0.1,
                    700.0,
                    0.18 * stuck,
                    False,
                    stuck,
                ),
            )
            if k % 2 == 0:
                rec.write(sp, now_us, (x - 0.05, y, 2.0, 0, 0, 0, 0, 1, 1))
            if k % 100 == 0:
                rec.write(rs, now_us, (0.1 * stuck, 0.1 * stuck, 0.18, 700.0))
            if k == 5000:
                rec.write(
                    rec.topic("/fault"), now_us, {"event": "inject", "prop": 1, "angle_rad": 0.18}
                )
            if k % 4000 == 0:
                rec.write(rec.topic("/mission/event"), now_us, {"event": "reached", "seq": k})


def test_info_summary_figures(tmp_path: Path) -> None:
    path = tmp_path / "flight.mcap"
    _synthetic_flight(path)
    info = logtools.summarize(path)
    assert info["complete"] and not info["needs_recovery"]
    assert info["duration_s"] == pytest.approx(20.0)
    assert info["topics"]["/plant/state"]["count"] == 20_001
    assert info["topics"]["/plant/state"]["rate_hz"] == pytest.approx(1000.0)
    assert info["topics"]["/setpoint"]["rate_hz"] == pytest.approx(500.0)
    assert info["faults"] == [{"t_s": 5.0, "event": "inject", "prop": 1, "angle_rad": 0.18}]
    assert info["mission"]["item_count"] == 5 and info["mission"]["events"] == {"reached": 6}
    # the setpoint runs at 500 Hz and is held in between: the error is 5 cm plus up to one
    # control period of motion (1.5 mm/ms * 1 ms)
    assert info["setpoint_error"]["rmse_m"] == pytest.approx(0.05, abs=2e-3)
    assert info["setpoint_error"]["rmse_z_m"] == 0.0
    assert info["tracking"] is None  # no planned path in /mission/items
    assert info["yaw_rate"]["r_meas_mean_rad_s"] == pytest.approx(0.1)
    assert info["yaw_rate"]["r_star_rad_s"] == pytest.approx(0.1)


def test_cli_info_plot_export_recover(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    path = tmp_path / "flight.mcap"
    _synthetic_flight(path)
    assert cli(["log", "info", str(path)]) == 0
    out = capsys.readouterr().out
    assert "/plant/state" in out and "1000.0 Hz" in out and "complete" in out
    assert cli(["log", "info", str(path), "--json"]) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["setpoint_error"]["samples"] == 20_001 and info["needs_recovery"] is False

    png = tmp_path / "plots" / "f.png"
    assert cli(["log", "plot", str(path), "--out", str(png)]) == 0
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"

    out_dir = tmp_path / "csv"
    assert cli(["log", "export", str(path), "--out", str(out_dir)]) == 0
    files = sorted(p.name for p in out_dir.iterdir())
    assert "plant_state.csv" in files and "fault.csv" in files and "setpoint.csv" in files
    lines = (out_dir / "plant_state.csv").read_text().splitlines()
    assert len(lines) == 20_002
    assert lines[0].startswith("now_us,t_s,pos_enu_m[0],pos_enu_m[1],pos_enu_m[2],vel_enu_m_s[0]")
    assert lines[-1].split(",")[0] == "20000000"
    fault = (out_dir / "fault.csv").read_text().splitlines()
    assert fault[0] == "now_us,t_s,event,prop,angle_rad" and fault[1].startswith("5000000,")

    assert cli(["log", "recover", str(path)]) == 0
    assert "already complete" in capsys.readouterr().out
    cut = tmp_path / "cut.mcap"
    data = path.read_bytes()
    cut.write_bytes(data[: len(data) * 2 // 3])
    assert cli(["log", "info", str(cut)]) == 0
    captured = capsys.readouterr()
    assert "needs recovery: run `cvpp-sitl log recover" in captured.out
    assert "needs recovery" in captured.err
    assert cli(["log", "recover", str(cut)]) == 0
    assert "recovered" in capsys.readouterr().out
    assert logtools.scan(tmp_path / "cut.recovered.mcap").complete


@pytest.mark.parametrize("kind", ["missing", "text", "empty", "directory", "short"])
def test_cli_bad_paths_one_line_exit_2(
    tmp_path: Path, capsys: pytest.CaptureFixture, kind: str
) -> None:
    target = tmp_path / "x.mcap"
    if kind == "text":
        target.write_text("hello, not a log\n")
    elif kind == "empty":
        target.write_bytes(b"")
    elif kind == "directory":
        target.mkdir()
    elif kind == "short":
        target.write_bytes(recmod.MAGIC[:5])
    for sub in (
        ["info"],
        ["plot", "--out", str(tmp_path / "p.png")],
        ["export", "--out", str(tmp_path / "d")],
        ["recover"],
    ):
        assert cli(["log", sub[0], str(target), *sub[1:]]) == 2
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and "error:" in err and "Traceback" not in err


def test_foxglove_layout_refers_to_catalogue_fields() -> None:
    layout = Path(__file__).parent.parent / "foxglove" / "cvpp-sitl.layout.json"
    doc = json.loads(layout.read_text())
    paths = re.findall(r'"(/[a-z_/]+)\.([a-z0-9_]+)(?:\[(\d+)\])?"', json.dumps(doc))
    assert len(paths) >= 15
    for topic, name, index in paths:
        spec = CATALOGUE[topic]
        (f,) = [f for f in spec.fields if f.name == name]
        assert (index == "" and f.count == 1) or int(index) < f.count
    for panel in doc["configById"].values():
        for key in ("topicToRender", "topicPath", "followTopic"):
            if key in panel:
                assert panel[key] in CATALOGUE


def test_bench_recorder_prints_cost() -> None:
    mix = recmod.bench_recorder(n=20_000)
    state_only = recmod.bench_recorder(n=20_000, mix=False)
    print(f"recorder: {mix:.2f} us/msg (topic mix), {state_only:.2f} us/msg (/plant/state)")
    assert mix > 0 and state_only > 0


def test_default_log_path_is_new_each_time(tmp_path: Path) -> None:
    first = recmod.default_log_path(tmp_path / "logs")
    assert first.parent == tmp_path / "logs" and first.suffix == ".mcap"
    first.parent.mkdir()
    first.write_bytes(b"")
    second = recmod.default_log_path(tmp_path / "logs")
    assert second != first and not second.exists()


@pytest.mark.parametrize("compression", ["none", "lz4", "zstd"])
def test_every_compression_reads_back_in_mcap(tmp_path: Path, compression: str) -> None:
    path = tmp_path / f"{compression}.mcap"
    with Recorder(path, compression=compression, flush_interval_us=50_000) as rec:
        _write_state_steps(rec, 0, 400)
    with path.open("rb") as f:
        reader = make_reader(f, validate_crcs=True)
        times = [m.log_time for _, _, m in reader.iter_messages(topics=["/plant/state"])]
        assert {c.compression for c in reader.get_summary().chunk_indexes} == {
            "" if compression == "none" else compression
        }
    assert times == [k * 1_000_000 for k in range(400)]


def test_mavlink_recorded_as_bytes_is_decoded_by_the_log_tools(tmp_path: Path) -> None:
    """Issue 14: the vehicle's outbound MAVLink goes in as its bytes and name only (no
    pymavlink decode in the loop); the log tools decode the fields from the bytes on reading,
    in the decoded form's JSON (NaN as null, bytes as base64), the CSV export too. The values
    are the wire's (float32 where the message has float fields)."""
    from cvpp_sitl.link.dialect import Packer, parse_datagram
    from cvpp_sitl.link.dialect import mavlink as mav

    packer = Packer(1, 1)
    msgs = [mav.MAVLink_attitude_message(1000, 0.1, -0.2, float("nan"), 0.0, 1.5, -2.5),
            mav.MAVLink_statustext_message(4, b"Fault: propeller 1"),
            mav.MAVLink_heartbeat_message(2, 3, 81, 4, 4, 3)]
    path = tmp_path / "raw.mcap"
    rec = Recorder(path)
    frames = []
    for k, m in enumerate(msgs):
        raw = packer.pack(m)
        frames.append(raw)
        rec.write_raw_mavlink("out", "udpout:127.0.0.1:14550", 1000 * k, raw, name=m.get_type())
    rec.close()
    with open(path, "rb") as f:  # in the file: the bytes and the name, no fields
        stored = [json.loads(m.data) for _, _, m in make_reader(f).iter_messages()]
    assert [s["fields"] for s in stored] == [{}, {}, {}]
    assert [s["name"] for s in stored] == ["ATTITUDE", "STATUSTEXT", "HEARTBEAT"]
    got = [m.data for m in logtools.read_log(path, ["/mavlink/out"])]
    for value, raw in zip(got, frames, strict=True):
        assert recmod.base64.b64decode(value["raw"]) == raw
        wire = parse_datagram(raw)[0][0]  # the values as sent (float32 on the wire)
        want = json.loads(recmod.encode_json(
            {k: v for k, v in wire.to_dict().items() if k != "mavpackettype"}))
        assert value["fields"] == want
    assert got[0]["fields"]["yaw"] is None and got[1]["fields"]["text"] == "Fault: propeller 1"
    out = logtools.export_csv(path, tmp_path / "csv")
    text = next(p for p in out if "mavlink" in p.name).read_text()
    assert "Fault: propeller 1" in text


def test_write_rows_is_write_row_by_row(tmp_path):
    """Issue 14: a control period's /plant/state rows go into the log with one ``struct`` call
    (``write_rows``); the log holds the same messages at the same times, and its chunks end
    where row-by-row writes end them (a chunk boundary inside a block falls back to them)."""
    rng = np.random.default_rng(5)
    spec = CATALOGUE["/plant/state"]
    blocks = []
    t = 0
    for _ in range(200):
        n = int(rng.integers(1, 6))
        times = [t + 1000 * (k + 1) for k in range(n)]
        t = times[-1]
        blocks.append((times, [list(sample(spec, rng)) for _ in range(n)]))
    blocks.append(([t + 1000, t + 2000], [[1.5] * 23 + [1], [2.5] * 23 + [2]]))  # bool as float

    def log(path, batched):
        rec = Recorder(path, flush_interval_us=7_000)
        topic = rec.topic("/plant/state")
        for times, rows in blocks:
            if batched:
                rec.write_rows(topic, times, [list(r) for r in rows])
            else:
                for t_us, r in zip(times, rows, strict=True):
                    rec.write(topic, t_us, r)
        rec.close()
        with open(path, "rb") as f:
            reader = make_reader(f)
            msgs = [(m.log_time, m.data) for _s, _c, m in reader.iter_messages()]
            chunks = [(c.message_start_time, c.message_end_time, c.chunk_length)
                      for c in reader.get_summary().chunk_indexes]
        return msgs, chunks

    one_by_one, batched = log(tmp_path / "a.mcap", False), log(tmp_path / "b.mcap", True)
    assert len(one_by_one[0]) == sum(len(b[0]) for b in blocks)
    assert len(one_by_one[1]) > 50  # many chunk boundaries, some inside a block
    assert batched == one_by_one
    NullRecorder().write_rows(NullRecorder().topic("/plant/state"), [1], [[0.0] * 24])
