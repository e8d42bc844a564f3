"""Issue 14: the control period's glue in compiled calls (autopilot/vehicle.py) gives what the
numpy code it replaces gives, bit for bit."""

from __future__ import annotations

import numpy as np
from mcap.reader import make_reader

from cvpp_sitl.autopilot.vehicle import (
    STATE_RECORD_SIZE,
    command_kernel,
    state_record_template,
    state_records,
)
from cvpp_sitl.control.controller import O_PITCH, O_W0
from cvpp_sitl.control.fdi import probe_kernel
from cvpp_sitl.logs import recorder as recmod
from cvpp_sitl.logs.recorder import CATALOGUE, NullRecorder, Recorder, Topic
from cvpp_sitl.model import plant as pl


def test_command_kernel_is_the_numpy_sequence():
    rng = np.random.default_rng(2)
    limit = 0.3142
    for k in range(400):
        o = rng.normal(scale=0.3, size=(1, 16))
        amp = np.array([0.0 if k % 3 == 0 else rng.normal(scale=0.05)])
        probe, depleted = bool(k % 2), bool(k % 5 == 0)
        # the numpy sequence of SimVehicle.control_step before issue 14's kernel
        want_cmd = np.zeros((1, 4))
        want_cmd[0] = o[0, O_PITCH:O_PITCH + 4]
        if probe:
            probe_kernel(want_cmd, amp.copy(), limit)
        want_inputs = rng.normal(size=pl.NU)
        got_inputs = want_inputs.copy()
        want_inputs[pl.U_PITCH_CMD] = want_cmd[0]
        want_inputs[pl.U_OMEGA0_CMD] = 0.0 if depleted else o[0, O_W0]
        cmd, est_cmd, fdi_cmd = np.full((1, 4), 9.0), np.zeros((1, 4)), np.zeros((1, 4))
        command_kernel(o, cmd, probe, amp, limit, est_cmd, fdi_cmd, got_inputs, depleted)
        assert cmd.tobytes() == want_cmd.tobytes()
        assert est_cmd.tobytes() == want_cmd.tobytes() == fdi_cmd.tobytes()
        assert got_inputs.tobytes() == want_inputs.tobytes()


def test_state_records_are_struct_pack_of_the_rows():
    """period_kernel's /plant/state records (state_records) are the bytes the recorder's
    struct packs for the same rows and times, NaN, infinities, signed zeros included."""
    rng = np.random.default_rng(8)
    rec = NullRecorder()
    topic = Topic(CATALOGUE["/plant/state"], 3)
    template = state_record_template(topic)
    assert template is not None
    assert state_record_template(rec.topic("/plant/state")) is None  # no channel: no records
    special = [0.0, -0.0, np.nan, np.inf, -np.inf, 5e-324]
    for k in range(300):
        n = int(rng.integers(1, 5))
        rows = rng.normal(scale=10.0, size=(n, 23))
        rows[:, 22] = rng.choice([0.0, 1.0, np.nan, -0.0], size=n)
        if k % 2:
            rows[rng.random((n, 23)) < 0.2] = special[k % len(special)]
        t0_ns, dt_ns, stuck = int(rng.integers(0, 2**50)), 1_000_000, int(rng.integers(0, 5))
        out = np.zeros(4 * STATE_RECORD_SIZE, np.uint8)
        state_records(rows, n, template, t0_ns, dt_ns, stuck, out)
        want = b"".join(topic._pack(t0_ns + (i + 1) * dt_ns, t0_ns + (i + 1) * dt_ns, 0x100,
                                    *rows[i].tolist(), stuck) for i in range(n))
        assert out[:n * STATE_RECORD_SIZE].tobytes() == want



def fix_log_start(monkeypatch) -> None:
    """The recorder's wall-clock start (in the log's metadata) fixed, so two logs compare."""
    real = recmod._dt

    class FixedClock:
        UTC = real.UTC

        class datetime:
            @staticmethod
            def now(tz):
                return real.datetime(2026, 12, 18, tzinfo=tz)

    monkeypatch.setattr(recmod, "_dt", FixedClock)

def test_write_records_is_write_one_by_one(tmp_path, monkeypatch):
    """Recorder.write_records of packed records: the same file, byte for byte, as write() of
    each row, with chunk boundaries inside the periods."""
    rng = np.random.default_rng(9)
    fix_log_start(monkeypatch)
    periods = [rng.normal(size=(4, 23)) for _ in range(300)]

    def log(path, packed):
        rec = Recorder(path, flush_interval_us=7_000)
        topic, other = rec.topic("/plant/state"), rec.topic("/setpoint")
        template = state_record_template(topic)
        out = np.zeros(4 * STATE_RECORD_SIZE, np.uint8)
        for p, rows in enumerate(periods):
            t0 = 4000 * p
            rec.write(other, t0, (1.0,) * 7 + (0, -1))
            if packed:
                state_records(rows, 4, template, t0 * 1000, 1_000_000, 2, out)
                rec.write_records(topic, t0, 1000, memoryview(out), STATE_RECORD_SIZE)
            else:
                for k in range(4):
                    rec.write(topic, t0 + 1000 * (k + 1), [*rows[k].tolist(), 2])
        rec.close()
        with open(path, "rb") as f:
            chunks = len(make_reader(f).get_summary().chunk_indexes)
        return path.read_bytes(), chunks

    (a, chunks), (b, _) = log(tmp_path / "a.mcap", False), log(tmp_path / "b.mcap", True)
    assert chunks > 100  # chunk boundaries, many of them inside a period's records
    assert a == b


def test_vehicle_steps_without_a_log_and_with_a_null_recorder():
    """The compiled period without a recorder (``--log none``) and with the NullRecorder: no
    records to pack (the first version of state_records' packing passed None to the kernel
    there, a typing error at the first period)."""
    from cvpp_sitl.autopilot.vehicle import SimVehicle

    for recorder in (None, NullRecorder()):
        v = SimVehicle(recorder=recorder)
        for _ in range(5):
            v.control_step()
        assert v.now_us == 5 * 4000
        assert not v._state_pack


def test_control_records_are_struct_pack_of_the_rows(tmp_path, monkeypatch):
    """control_records' /controller/output, /estimator/state and /setpoint records are the
    bytes write() packs for the values the vehicle logs (NaN yaw, no seq, signed zeros), and
    Recorder.write_packed of them gives the same file as write() of each, byte for byte, with
    chunk boundaries among them."""
    from cvpp_sitl.autopilot.vehicle import (
        CONTROL_RECORD_SIZES,
        control_record_templates,
        control_records,
    )

    rng = np.random.default_rng(12)
    fix_log_start(monkeypatch)
    assert control_record_templates([NullRecorder().topic(n) for n in (
        "/controller/output", "/estimator/state", "/setpoint")]) is None
    periods = []
    for k in range(400):
        o = rng.normal(size=(1, 16))
        o[0, 12] = float(k % 2)  # the law
        e = rng.normal(size=(1, 16))
        euler = rng.normal(size=(1, 3))
        pos, vel = rng.normal(size=3), rng.normal(size=3)
        if k % 5 == 0:
            pos[1], vel[2], e[0, 3] = -0.0, np.nan, np.inf
        yaw = np.array([np.nan if k % 3 else rng.normal()])
        periods.append((o, e, euler, pos, vel, yaw, k % 7, -1 if k % 4 else k))

    def log(path, packed):
        rec = Recorder(path, flush_interval_us=9_000)
        topics = [rec.topic(n) for n in ("/controller/output", "/estimator/state", "/setpoint")]
        templates = control_record_templates(topics)
        out = np.zeros(sum(CONTROL_RECORD_SIZES), np.uint8)
        for p, (o, e, euler, pos, vel, yaw, phase, seq) in enumerate(periods):
            t = 4000 * p
            if packed:
                control_records(o, e, euler, pos, vel, yaw, phase, seq, t * 1000, templates, out)
                rec.write_packed(topics, t, memoryview(out), CONTROL_RECORD_SIZES)
            else:  # what _record_control writes without the kernel
                row = o[0].tolist()
                vals = row[0:12]
                vals.append(int(row[12]))
                rec.write(topics[0], t, vals)
                est = e[0].tolist()
                rec.write(topics[1], t, (*est[0:6], *euler[0].tolist(), *est[10:13]))
                rec.write(topics[2], t, (*pos.tolist(), *vel.tolist(), yaw.item(0), phase, seq))
        rec.close()
        with open(path, "rb") as f:
            chunks = len(make_reader(f).get_summary().chunk_indexes)
        return path.read_bytes(), chunks

    (a, chunks), (b, _) = log(tmp_path / "a.mcap", False), log(tmp_path / "b.mcap", True)
    assert chunks > 100
    assert a == b
