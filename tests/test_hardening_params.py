"""Issue 11, items 3, 4 and 9 (command line): parameters persist as ArduPilot's do, SIM_SPEEDUP
stays within what pacing honours, and extreme command-line values are one-line errors.

The command line is driven through ``cvpp_sitl.cli.main`` in this process, on a loopback udpin
link of a free port, without a flight log.
"""

from __future__ import annotations

import os
import stat
from pathlib import Path

import pytest

from cvpp_sitl.cli import build_parser, main
from cvpp_sitl.cli.run import build_runtime
from cvpp_sitl.link.dialect import Packer, parse_datagram
from cvpp_sitl.link.dialect import mavlink as mav
from cvpp_sitl.sim.runtime import RunConfig, Runtime

GCS = Packer(255, 190)
LINK = ["--link", "udpin:127.0.0.1:0", "--log", "none"]


def _runtime(*argv: str) -> Runtime:
    return build_runtime(build_parser().parse_args(["run", *LINK, *argv]))


def _param_set(rt: Runtime, name: str, value: float) -> list:
    sent = []
    rt._send = lambda out: sent.extend(out)
    rt.feed(GCS.pack(mav.MAVLink_param_set_message(rt.config.sysid, 1, name.encode(), value,
                                                   mav.MAV_PARAM_TYPE_REAL32)), link_id=0)
    return [m for _, d in sent for m in parse_datagram(d)[0]]


def _storage(rt: Runtime, action: int) -> list:
    sent = []
    rt._send = lambda out: sent.extend(out)
    rt.feed(GCS.pack(mav.MAVLink_command_long_message(
        rt.config.sysid, 1, mav.MAV_CMD_PREFLIGHT_STORAGE, 0, action, 0, 0, 0, 0, 0, 0)),
        link_id=0)
    return [m for _, d in sent for m in parse_datagram(d)[0]]


def _one_line_error(capsys, rc: int, *words: str) -> str:
    err = capsys.readouterr().err
    assert rc == 2, err
    assert "Traceback" not in err
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    for w in words:
        assert w in lines[0], lines[0]
    return lines[0]


# --- item 3: parameter files ----------------------------------------------------------------


def test_a_typo_in_the_params_path_is_an_error_not_a_run_on_defaults(tmp_path, capsys):
    rc = main(["run", *LINK, "--params", str(tmp_path / "vehicel.parm"), "--duration-s", "0.01"])
    _one_line_error(capsys, rc, "vehicel.parm", "does not exist", "--params-create")


def test_params_create_starts_a_new_file_at_the_first_param_set(tmp_path):
    path = tmp_path / "new.parm"
    rt = _runtime("--params", str(path), "--params-create")
    assert not path.exists()
    _param_set(rt, "WPNAV_SPEED", 350.0)
    assert path.read_text() == "WPNAV_SPEED 350\n"


def test_every_param_set_is_stored_without_preflight_storage(tmp_path):
    # QGroundControl never sends PREFLIGHT_STORAGE to an ArduPilot vehicle.
    path = tmp_path / "v.parm"
    path.write_text("WPNAV_SPEED 200\n")
    rt = _runtime("--params", str(path))
    _param_set(rt, "WPNAV_SPEED", 350.0)
    _param_set(rt, "RTL_ALT", 2500.0)
    assert path.read_text() == "WPNAV_SPEED 350\nRTL_ALT 2500\n"
    again = _runtime("--params", str(path))
    assert again.params.get("WPNAV_SPEED") == 350.0 and again.params.get("RTL_ALT") == 2500.0


def test_a_save_keeps_comments_other_values_the_files_sysid_its_mode_and_its_symlink(tmp_path):
    real = tmp_path / "real.parm"
    real.write_text("# my quad, tuned 2024-05-01\n"
                    "SYSID_THISMAV 7   # the second vehicle\n"
                    "\n"
                    "WPNAV_SPEED,200\n"
                    "  RTL_ALT 2000 # keep this low\n")
    os.chmod(real, 0o600)
    link = tmp_path / "vehicle.parm"
    link.symlink_to(real.name)
    rt = _runtime("--params", str(link), "--param", "WPNAV_RADIUS=300", "--speedup", "0")
    assert rt.config.sysid == 7  # no --sysid: the file's SYSID_THISMAV
    _param_set(rt, "WPNAV_SPEED", 350.0)
    (ack,) = [m for m in _storage(rt, 1) if m.get_type() == "COMMAND_ACK"]  # MAVProxy-style
    assert ack.result == mav.MAV_RESULT_ACCEPTED
    assert link.is_symlink() and os.readlink(link) == real.name
    assert stat.S_IMODE(real.stat().st_mode) == 0o600
    # the value changed on its own line; comments, order and the command line's values
    # (WPNAV_RADIUS, SIM_SPEEDUP) left alone
    assert real.read_text() == ("# my quad, tuned 2024-05-01\n"
                                "SYSID_THISMAV 7   # the second vehicle\n"
                                "\n"
                                "WPNAV_SPEED,350\n"
                                "  RTL_ALT 2000 # keep this low\n")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["real.parm", "vehicle.parm"]


def test_writes_are_atomic_temp_file_fsync_rename(tmp_path, monkeypatch):
    from cvpp_sitl.autopilot import paramstore

    path = tmp_path / "v.parm"
    path.write_text("WPNAV_SPEED 200\n")
    rt = _runtime("--params", str(path))
    calls = []
    real_fsync, real_replace = os.fsync, os.replace
    monkeypatch.setattr(paramstore.os, "fsync", lambda fd: (calls.append("fsync"),
                                                            real_fsync(fd))[1])
    monkeypatch.setattr(paramstore.os, "replace", lambda a, b: (calls.append(("replace", b)),
                                                                real_replace(a, b))[1])
    inode = path.stat().st_ino
    _param_set(rt, "WPNAV_SPEED", 350.0)
    assert calls[0] == "fsync" and calls[1] == ("replace", path.resolve())
    assert path.stat().st_ino != inode  # a new file swapped in, never rewritten in place


def test_an_unwritable_parameter_file_is_announced_and_the_vehicle_runs_on(tmp_path):
    folder = tmp_path / "gone"
    folder.mkdir()
    rt = _runtime("--params", str(folder / "v.parm"), "--params-create")
    folder.rmdir()  # the folder disappears under the vehicle (an unmounted disk)
    msgs = _param_set(rt, "WPNAV_SPEED", 350.0)
    texts = [m.text for m in msgs if m.get_type() == "STATUSTEXT"]
    assert any("Parameters not saved" in t for t in texts), texts
    assert rt.params.get("WPNAV_SPEED") == 350.0  # applied for this run
    (ack,) = [m for m in _storage(rt, 1) if m.get_type() == "COMMAND_ACK"]
    assert ack.result == mav.MAV_RESULT_FAILED


def test_params_none_stores_nothing_and_the_default_file_is_per_instance(tmp_path, monkeypatch):
    from cvpp_sitl.autopilot.paramstore import default_params_path

    assert default_params_path(0) == Path("cvpp-sitl-0.parm")
    assert default_params_path(3, tmp_path) == tmp_path / "cvpp-sitl-3.parm"
    monkeypatch.chdir(tmp_path)
    rt = _runtime("--params", "none")
    _param_set(rt, "WPNAV_SPEED", 350.0)
    assert list(tmp_path.iterdir()) == []
    rt = _runtime()  # the default: this instance's file in the working directory
    _param_set(rt, "WPNAV_SPEED", 350.0)
    assert (tmp_path / "cvpp-sitl-0.parm").read_text() == "WPNAV_SPEED 350\n"
    assert _runtime().params.get("WPNAV_SPEED") == 350.0


def test_reset_to_defaults_clears_the_values_and_keeps_the_comments(tmp_path):
    path = tmp_path / "v.parm"
    path.write_text("# comment\nWPNAV_SPEED 300\n")
    rt = _runtime("--params", str(path))
    (ack,) = [m for m in _storage(rt, 2) if m.get_type() == "COMMAND_ACK"]
    assert ack.result == mav.MAV_RESULT_ACCEPTED
    assert rt.params.get("WPNAV_SPEED") == 200.0
    assert path.read_text() == "# comment\n"


@pytest.mark.parametrize(
    ("content", "words"),
    [
        ("WPNAV_SPEED 1e39\n", ["v.parm:1", "WPNAV_SPEED"]),
        ("# ok\nSIM_OMEGA0 -1e300\n", ["v.parm:2", "SIM_OMEGA0"]),
        ("NOT_A_PARAM 1\n", ["v.parm:1", "unknown parameter"]),
        ("WPNAV_SPEED fast\n", ["v.parm:1", "not a number"]),
        ("WPNAV_SPEED 1 2\n", ["v.parm:1", "NAME VALUE"]),
    ],
)
def test_a_bad_parameter_file_is_one_line_naming_file_and_line(tmp_path, capsys, content, words):
    path = tmp_path / "v.parm"
    path.write_text(content)
    rc = main(["run", *LINK, "--params", str(path), "--duration-s", "0.01"])
    _one_line_error(capsys, rc, *words)


def test_a_directory_as_params_is_one_line(tmp_path, capsys):
    rc = main(["run", *LINK, "--params", str(tmp_path), "--duration-s", "0.01"])
    _one_line_error(capsys, rc, "directory")


# --- item 4: SIM_SPEEDUP ----------------------------------------------------------------------


@pytest.mark.parametrize("value", [1e-30, 1e-6, 0.0199])
def test_a_speedup_pacing_cannot_honour_is_refused_by_param_set(value):
    rt = Runtime(RunConfig(links=("udpin:127.0.0.1:0",), speedup=0.0))
    msgs = _param_set(rt, "SIM_SPEEDUP", value)
    assert rt.params.get("SIM_SPEEDUP") == 0.0
    assert rt.pacer.speedup == 0.0
    text = "".join(m.text for m in msgs if m.get_type() == "STATUSTEXT")  # 50-char chunks
    assert "SIM_SPEEDUP must be 0 or in [0.02, 1000]" in text, text


def test_the_smallest_speedup_is_accepted_from_the_wire():
    rt = Runtime(RunConfig(links=("udpin:127.0.0.1:0",), speedup=0.0))
    _param_set(rt, "SIM_SPEEDUP", 0.02)  # float32(0.02) is 0.0199999995...: still the bound
    assert rt.params.get("SIM_SPEEDUP") == 0.02 and rt.pacer.speedup == 0.02


@pytest.mark.parametrize("value", ["1e-6", "1e308", "-1", "2000"])
def test_a_speedup_pacing_cannot_honour_is_refused_on_the_command_line(capsys, value):
    rc = main(["run", *LINK, "--params", "none", "--speedup", value, "--duration-s", "0.01"])
    _one_line_error(capsys, rc, "--speedup")


def test_a_vehicle_slowed_down_by_mistake_recovers_at_the_next_param_set():
    # At 0.02 with a 50 Hz control rate one step waits 1 s of wall time; a PARAM_SET
    # SIM_SPEEDUP 1 arriving during that wait ends it at once (the old pacer's deadline is
    # dropped), it does not wait the old deadline out.
    class Clock:
        t = 50.0

        def __call__(self):
            return self.t

    clock = Clock()
    rt = Runtime(RunConfig(links=("udpin:127.0.0.1:0",), speedup=0.02, duration_s=0.04,
                           params={"CTL_RATE_HZ": 50}), clock=clock)
    waits = []

    def waiter(timeout_s):
        waits.append(timeout_s)
        clock.t += timeout_s
        if len(waits) == 1:
            rt.feed(GCS.pack(mav.MAVLink_param_set_message(
                1, 1, b"SIM_SPEEDUP", 1.0, mav.MAV_PARAM_TYPE_REAL32)), link_id=0)

    rt._serve_while_waiting = waiter
    rt.run(install_signals=False)
    assert rt.pacer.speedup == 1.0
    assert rt.vehicle.now_us == 40_000
    # 1 slice of the old 1 s wait, then at speedup 1 the second 20 ms step: 0.25 s + 0.02 s
    assert sum(waits) < 0.3, waits


# --- item 9: extreme command-line values --------------------------------------------------------


@pytest.mark.parametrize(
    "argv",
    [
        ["--speedup", "1e308"],
        ["--param", "WPNAV_SPEED=1e39"],
        ["--param", "SIM_OMEGA0=-1e39"],
        ["--omega0", "1e39"],
        ["--duration-s", "1e308"],
        ["--stuck-prop", "1", "--stuck-angle", "1e39"],
        ["--home", "1e308,0,0"],
        ["--mission", "missions/square.plan", "--auto-start-s", "1e308"],
        ["--param", "SYSID_THISMAV=1e300"],
        ["--param", "ARMING_CHECK=1e300"],
        ["--param", "NOT_A_PARAM=1"],
        ["--seed", "-1"],
        ["--sysid", "0"],
        ["--sysid", "100000000000000000000"],
    ],
)
def test_extreme_command_line_values_are_one_line_errors(capsys, argv):
    extra = [] if "--duration-s" in argv else ["--duration-s", "0.01"]
    rc = main(["run", *LINK, "--params", "none", *argv, *extra])
    _one_line_error(capsys, rc)
