"""Stopping is one request, however many times it is asked for: no exit code, client or log lost.

A user presses Ctrl-C twice; a supervisor (``cvpp-sitl swarm``, a test harness, systemd) sends
SIGINT and then SIGTERM; a terminal sends SIGINT to the whole process group while the swarm
passes one on too. Each case ends as one clean stop: the flight log complete and indexed, the
exit code 0. Both checks run in a child process: a signal that escaped there must not
interrupt pytest itself.

The defects these guard (CI, stop 17): the swarm sent each vehicle SIGINT twice (once to all,
then again from :func:`stop_process`), and the runtime gave SIGINT back to Python's default
handler before closing the log, so the second one raised KeyboardInterrupt in the middle of the
close: the vehicle exited 130 (or died of the signal) and the swarm with it. ``replay`` did the
same before closing its sockets.
"""

import json
import subprocess
import sys
import textwrap

import pytest
from mcap.reader import make_reader

#: the child programs' shared part: a stop asked for again (SIGINT, SIGTERM) while ``obj``
#: closes (its log, its sockets)
_ASK_AGAIN_ON_CLOSE = textwrap.dedent("""
    import os, signal

    def ask_again_on_close(obj):
        real_close = obj.close

        def close():
            for sig in (signal.SIGINT, signal.SIGTERM):
                os.kill(os.getpid(), sig)
            real_close()

        obj.close = close
""")

_RUNTIME_SCRIPT = _ASK_AGAIN_ON_CLOSE + textwrap.dedent("""
    import sys
    from cvpp_sitl.logs.recorder import Recorder
    from cvpp_sitl.sim.runtime import RunConfig, Runtime

    rt = Runtime(RunConfig(links=("udpin:127.0.0.1:0",), speedup=0.0, duration_s=0.5),
                 recorder=Recorder(sys.argv[1], {"test": "stop_signals"}))
    ask_again_on_close(rt)  # while the log closes
    summary = rt.run()
    print("stopped", summary["sim_time_s"])
""")


def test_a_second_stop_signal_while_the_log_closes_costs_nothing(tmp_path):
    log = tmp_path / "flight.mcap"
    proc = subprocess.run([sys.executable, "-c", _RUNTIME_SCRIPT, str(log)], capture_output=True,
                          text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.startswith("stopped 0.5"), proc.stdout
    with log.open("rb") as f:
        summary = make_reader(f).get_summary()  # complete and indexed
    assert summary is not None and summary.statistics.message_count > 0


_REPLAY_SCRIPT = _ASK_AGAIN_ON_CLOSE + textwrap.dedent("""
    from cvpp_sitl.link.dialect import Packer
    from cvpp_sitl.link.dialect import mavlink as mav
    from cvpp_sitl.logs.replay import ReplayMessage, TelemetryReplay

    beat = Packer(1, 1).pack(mav.MAVLink_heartbeat_message(2, 3, 0, 0, 0, 3))
    frames = [ReplayMessage(k * 20_000, "all", 0, beat) for k in range(10)]
    replay = TelemetryReplay(frames, ["udpin:127.0.0.1:0"], speedup=0.0)
    ask_again_on_close(replay)  # while the sockets close
    print("replayed", replay.run().messages)
""")


def test_a_second_stop_signal_while_a_replay_closes_costs_nothing():
    proc = subprocess.run([sys.executable, "-c", _REPLAY_SCRIPT], capture_output=True,
                          text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.strip() == "replayed 10"


_SWARM_SCRIPT = textwrap.dedent("""
    import json, os, signal, subprocess, sys
    from cvpp_sitl.apps import swarm
    from cvpp_sitl.model.frames import Home

    # What the swarm sends, counted where it is sent: two signals sent a microsecond apart
    # reach a Python child as one call of its handler, so the child alone cannot tell.
    sent = []
    real_send = subprocess.Popen.send_signal
    def send_signal(proc, sig):
        sent.append((proc.args[-1], signal.Signals(sig).name))
        real_send(proc, sig)
    subprocess.Popen.send_signal = send_signal

    # Each stand-in vehicle takes any stop signal as one stop, as `cvpp-sitl run` does, and
    # shuts down in 0.5 s (as a vehicle closes its log); "killed" dies of SIGKILL instead,
    # "done" ends at once (exit 0)
    CHILD = "\\n".join([
        "import os, signal, sys, time",
        "if sys.argv[1] == 'killed':",
        "    os.kill(os.getpid(), signal.SIGKILL)",
        "if sys.argv[1] == 'done':",
        "    sys.exit(0)",
        "got = []",
        "for sig in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP):",
        "    signal.signal(sig, lambda s, _f: got.append(s))",
        "print('ready', flush=True)",
        "while not got:",
        "    time.sleep(0.01)",
        "time.sleep(0.5)",
    ])
    kinds = sys.argv[2].split(",")
    swarm.vehicle_command = lambda i, home, run_args: [sys.executable, "-c", CHILD, kinds[i],
                                                       str(i)]

    # the swarm's stdout: once the stand-ins are up, the terminal's signal to the process group
    class Output:
        def __init__(self):
            self.ready = 0
        def write(self, text):
            if text.endswith("ready\\n"):
                self.ready += 1
                if self.ready == kinds.count("stops"):
                    os.killpg(os.getpgrp(), getattr(signal, sys.argv[1]))
        def flush(self):
            pass

    rc = swarm.run_swarm(len(kinds), Home(47.4, 8.5, 400.0), 8.0, [], out=Output())
    print(json.dumps({"exit": rc, "sent": sorted(sent)}))
""")


def _swarm(terminal_signal: str, kinds: str) -> dict:
    # the swarm leads its own process group here, as a command started from a shell does
    proc = subprocess.run([sys.executable, "-c", _SWARM_SCRIPT, terminal_signal, kinds],
                          capture_output=True, text=True, timeout=120, start_new_session=True)
    assert proc.returncode == 0, proc.stderr
    return json.loads(proc.stdout)


@pytest.mark.parametrize("terminal_signal", ["SIGINT", "SIGTERM", "SIGHUP"])  # Ctrl-C, kill,
def test_the_swarm_stops_each_vehicle_with_one_signal(terminal_signal):  # the terminal closed
    """The terminal's signal reaches the swarm's whole process group, vehicles included; the
    swarm passes one SIGINT on to each vehicle still running, and ends with their exit 0."""
    result = _swarm(terminal_signal, "stops,stops")
    assert result["exit"] == 0
    assert result["sent"] == [["0", "SIGINT"], ["1", "SIGINT"]]  # one SIGINT each, from the swarm


def test_a_vehicle_killed_by_a_signal_makes_the_swarm_fail():
    """Regression (review of d66e644): the swarm returned the largest exit code with a
    vehicle's -9 (killed by SIGKILL) read as 0: it exited 0. Now 128 + 9, as a shell says."""
    assert _swarm("SIGINT", "done,killed") == {"exit": 137, "sent": []}


_RUN_SCRIPT = textwrap.dedent("""
    import os, signal, sys
    from cvpp_sitl.cli import main, run as run_cli
    from cvpp_sitl.sim.runtime import Runtime

    when, log = sys.argv[1], sys.argv[2]

    def stop_now():
        for sig in (signal.SIGINT, signal.SIGHUP, signal.SIGINT):  # and again, and again
            os.kill(os.getpid(), sig)

    if when == "build":  # Ctrl-C while the vehicle is built (the first second of a run)
        real_build = run_cli.build_runtime
        def build(*args, **kw):
            stop_now()
            return real_build(*args, **kw)
        run_cli.build_runtime = build
    elif when == "end":  # asked again once the loop has ended (a supervisor's second signal)
        real_summary = Runtime.summary
        def summary(self):
            stop_now()
            return real_summary(self)
        Runtime.summary = summary
    sys.exit(main(["run", "--speedup", "0", "--duration-s", "0.5", "--link",
                   "udpin:127.0.0.1:0", "--log", log, "--quiet", "--params", "none"]))
""")


@pytest.mark.parametrize("when", ["build", "end"])
def test_run_takes_stop_signals_at_any_time_as_one_clean_stop(tmp_path, when):
    """Regression (review of d66e644): a Ctrl-C while ``cvpp-sitl run`` built its vehicle
    raised KeyboardInterrupt (exit 130, the flight log left unfinished), and so did a stop
    signal after the loop had ended; SIGHUP (the terminal closed) killed the vehicle outright.
    Now every one of them is the same stop: exit 0, the log complete and indexed."""
    log = tmp_path / "flight.mcap"
    proc = subprocess.run([sys.executable, "-c", _RUN_SCRIPT, when, str(log)],
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert "stopped at" in proc.stdout
    with log.open("rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None and summary.statistics.message_count > 0


_THREAD_SCRIPT = textwrap.dedent("""
    import gc, threading, warnings
    from cvpp_sitl.cli import main

    got = {}
    def call():
        got["exit"] = main(["run", "--link", "udpin:127.0.0.1:0", "--log", "none", "--params",
                            "none", "--quiet", "--duration-s", "0.1"])
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", ResourceWarning)
        thread = threading.Thread(target=call)
        thread.start()
        thread.join()
        gc.collect()
    unclosed = [str(w.message) for w in caught if issubclass(w.category, ResourceWarning)]
    print(got["exit"], len(unclosed))
""")


def test_run_off_the_main_thread_fails_with_its_sockets_closed():
    """Regression (review of c7e46ff): ``main(["run", ...])`` called from a thread (signal
    handlers can be set only in the main thread) failed after opening its links and left its
    socket unclosed (a ResourceWarning). It fails with a one-line error and closes them."""
    proc = subprocess.run([sys.executable, "-c", _THREAD_SCRIPT], capture_output=True,
                          text=True, timeout=120)
    assert proc.stdout.split() == ["2", "0"], (proc.stdout, proc.stderr)
    assert "error:" in proc.stderr and "main thread" in proc.stderr
