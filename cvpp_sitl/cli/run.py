"""``cvpp-sitl run``: the real-time MAVLink vehicle (the product's main job)."""

from __future__ import annotations

import math
import signal
import sys
from pathlib import Path

from . import UsageError, add_fault_options, fault_spec, finite_float, omega0_arg, prop_arg


def add_parser(subparsers) -> None:
    p = subparsers.add_parser(
        "run", help="run the emulated vehicle on MAVLink links (QGroundControl, MAVProxy, MAVSDK)",
        description="Run the CVPP quadcopter SITL in real time (or --speedup X) on MAVLink links.")
    p.add_argument("--link", action="append", metavar="URL",
                   help="udpout:HOST:PORT, udpin:HOST:PORT or tcpin:HOST:PORT (repeatable; "
                        "default: udpout:127.0.0.1:14550 and udpout:127.0.0.1:14540)")
    p.add_argument("--speedup", type=finite_float, default=None,
                   help="simulated seconds per wall second: 0 = as fast as possible, else "
                        "0.02..1000 (default: the parameter SIM_SPEEDUP, 1)")
    p.add_argument("--seed", type=int, default=0, help="seed of noise and gusts (default 0)")
    p.add_argument("--log", metavar="PATH",
                   help="MCAP flight log (default: a new file under logs/; 'none' for no log)")
    p.add_argument("--home", metavar="LAT,LON,ALT_M",
                   help="home position (default 47.397742,8.545594,488, PX4's)")
    p.add_argument("--stuck-prop", type=prop_arg, metavar="{1,2,3,4}",
                   help="propeller whose pitch servo is stuck from the start")
    p.add_argument("--stuck-angle", type=finite_float, metavar="RAD",
                   help="stuck pitch angle c [rad], within ±0.3142")
    p.add_argument("--omega0", type=omega0_arg, metavar="RAD_S|auto",
                   help="central motor speed [rad/s] or 'auto' (default: parameter SIM_OMEGA0, "
                        "707.7 rad/s)")
    p.add_argument("--duration-s", type=finite_float, metavar="S",
                   help="stop after this much simulated time")
    p.add_argument("--params", metavar="FILE|none",
                   help="parameter file, read at start; every accepted PARAM_SET is written to "
                        "it, as ArduPilot stores parameters (default: cvpp-sitl-N.parm of this "
                        "instance, N = 0 without --instance, in the working directory, created "
                        "when first needed; 'none': nothing stored)")
    p.add_argument("--params-create", action="store_true",
                   help="create the --params FILE if it does not exist (else a missing file is "
                        "an error: a typo must not run on defaults)")
    p.add_argument("--param", action="append", metavar="NAME=VALUE", default=[],
                   help="set a parameter at start (repeatable), e.g. SYS_FAILURE_EN=1")
    p.add_argument("--sysid", type=int, default=None,
                   help="MAVLink system id 1..255 (default: the parameter file's SYSID_THISMAV, "
                        "else 1, or 1 + N with --instance N)")
    p.add_argument("--signing-key", metavar="HEX64|PASSPHRASE",
                   help="MAVLink 2 signing: a 32-byte key as 64 hex digits, or a passphrase "
                        "(its SHA-256, as MAVProxy's 'signing setup PASSPHRASE'); unsigned and "
                        "wrongly signed messages are then refused (RADIO_STATUS excepted) and "
                        "every message sent is signed. Never logged")
    # issue 13: several vehicles, and the terminal
    p.add_argument("--instance", type=_instance_arg, default=None, metavar="N",
                   help="vehicle instance N (ArduPilot's -I N): system id 1 + N, default links "
                        "udpout 14550 (shared by every instance, as QGroundControl listens) and "
                        "udpout 14540 + N, udpin/tcpin ports of --link offset by 10 N, its own "
                        "parameter file (cvpp-sitl-N.parm) and flight log")
    p.add_argument("--quiet", action="store_true",
                   help="no live status line and no STATUSTEXT lines on the terminal")
    p.add_argument("--mission", metavar="FILE",
                   help="QGC .plan or QGC WPL 110 mission, loaded at start as if a ground station "
                        "had uploaded it (ground stations download it as usual)")
    p.add_argument("--auto-start-s", type=finite_float, metavar="S",
                   help="arm and start the --mission at this simulated time, as a script would "
                        "(inputs fixed in simulated time: the flight is the same at any speedup)")
    p.add_argument("--sensors", choices=("avionics", "state"),
                   help="what the flight controller measures: 'avionics' (default) IMU, GPS, "
                        "baro, magnetometer and the EKF; 'state' the paper's full state "
                        "(parameter SIM_SENSORS)")
    p.add_argument("--noise", action="store_true",
                   help="the paper's 20 dB noise on the full state (implies --sensors state)")
    from .world import add_mismatch_option, add_wind_options

    add_wind_options(p)
    add_mismatch_option(p)
    add_fault_options(p, knowledge_default=None)
    p.set_defaults(func=run)


MAX_INSTANCE = 99


def _instance_arg(text: str) -> int:
    import argparse

    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"instance must be an integer, got {text!r}") from None
    if not 0 <= value <= MAX_INSTANCE:
        raise argparse.ArgumentTypeError(f"instance must be 0..{MAX_INSTANCE}, got {value}")
    return value


def instance_links(links: tuple[str, ...] | None, instance: int | None) -> tuple[str, ...]:
    """The links of instance N: the defaults (GCS port shared, API port + N), or the given URLs
    with their listening (udpin/tcpin) ports offset by 10 N (0 = any port: kept)."""
    from cvpp_sitl.sim.transport import DEFAULT_LINKS, parse_url

    n = instance or 0
    if not links:
        if instance is None:
            return DEFAULT_LINKS
        return ("udpout:127.0.0.1:14550", f"udpout:127.0.0.1:{14540 + n}")
    out = []
    for url in links:
        u = parse_url(url)  # ValueError with a sentence for a bad URL
        if u.kind in ("udpin", "tcpin") and u.port and n:
            if u.port + 10 * n > 65535:
                raise UsageError(f"--instance {n}: port {u.port} + {10 * n} is beyond 65535")
            url = f"{u.kind}:{u.host}:{u.port + 10 * n}"
        out.append(url)
    return tuple(out)


def instance_sysid(args) -> int | None:
    """The system id the command line sets for this run: --sysid; else, for --instance N, 1 + N
    unless the instance's parameter file sets SYSID_THISMAV; else None (the parameter file's
    SYSID_THISMAV decides, or 1)."""
    if args.sysid is not None:
        return args.sysid
    if args.instance is None:
        return None
    from cvpp_sitl.sim.boot import boot_sysid

    path = params_file(args)
    if path is not None and boot_sysid(None, path, default=None) is not None:
        return None
    return 1 + args.instance


def params_file(args) -> str | None:
    """The parameter file of this run: ``--params FILE``, none for ``--params none``, else the
    instance's default file in the working directory (as ArduPilot SITL's eeprom.bin)."""
    from cvpp_sitl.autopilot.paramstore import default_params_path

    if args.params is None:
        return str(default_params_path(args.instance or 0))
    return None if args.params.strip().lower() == "none" else args.params


def check_new_log(path) -> None:
    """UsageError if ``path`` names an existing file or a folder: flight logs are never
    overwritten (a device such as /dev/null is fine)."""
    p = Path(path)
    if p.is_dir():
        raise UsageError(f"--log {p} is a directory; name a new file")
    if p.is_file():
        raise UsageError(f"--log {p} exists: flight logs are never overwritten; name a new "
                         "file (or leave --log out for a new one under logs/)")
    from cvpp_sitl.logs.tlog import tlog_path_for

    if p.suffix != ".tlog" and tlog_path_for(p).is_file():
        raise UsageError(f"--log {p}: its telemetry log {tlog_path_for(p)} exists and is never "
                         "overwritten; name a new file")


def redacted_argv(argv) -> list[str]:
    """``argv`` with the value of ``--signing-key`` (or an abbreviation argparse accepts)
    replaced: logs must not hold the key."""
    out, hide = [], False
    for a in argv:
        name, eq, _ = a.partition("=")
        is_key = len(name) >= 4 and "--signing-key".startswith(name)
        if hide:
            out.append("***")
            hide = False
        elif is_key and eq:
            out.append(f"{name}=***")
        else:
            out.append(a)
            hide = is_key
    return out


def _parse_param(text: str) -> tuple[str, float]:
    name, sep, value = text.partition("=")
    if not sep:
        raise UsageError(f"--param expects NAME=VALUE, got {text!r}")
    try:
        number = float(value)
    except ValueError:
        raise UsageError(f"--param {name}: {value!r} is not a number") from None
    if not math.isfinite(number):
        raise UsageError(f"--param {name}: value must be finite, got {value!r}")
    return name.strip().upper(), number


def build_runtime(args, transport=None):
    """The Runtime (with its recorder) that ``args`` of ``cvpp-sitl run`` describe.

    ``transport``: sockets already open (see :func:`run`), else the runtime opens its own.
    """
    from cvpp_sitl.link.signing import parse_key
    from cvpp_sitl.logs.recorder import Recorder, default_log_path
    from cvpp_sitl.model.frames import PX4_DEFAULT_HOME, parse_home
    from cvpp_sitl.sim.runtime import RunConfig, Runtime, initial_params

    from .world import mismatch_params

    sysid = instance_sysid(args)
    if sysid is not None and not 1 <= sysid <= 255:
        raise UsageError(f"--sysid must be 1..255, got {sysid}")
    links = instance_links(tuple(args.link or ()), args.instance)
    home = parse_home(args.home) if args.home else PX4_DEFAULT_HOME
    fault = fault_spec(args, from_start=True)
    params = dict(_parse_param(t) for t in args.param)
    if args.noise and args.sensors == "avionics":
        raise UsageError("--noise is the paper's full-state noise: it goes with --sensors state")
    if args.noise or args.sensors == "state":
        params.setdefault("SIM_SENSORS", 1)
    if args.noise:
        params.setdefault("SIM_NOISE_SNR", 20.0)
    if args.wind is not None:
        params.setdefault("SIM_WIND_SPD", args.wind[0])
        params.setdefault("SIM_WIND_DIR", args.wind[1] % 360.0)
    if args.turbulence is not None:
        params.setdefault("SIM_WIND_TURB", args.turbulence)
    if args.gust is not None:
        for name, value in zip(("SIM_WIND_GUST", "SIM_WIND_GUST_S", "SIM_WIND_GUST_T"),
                               (args.gust[0], *args.gust[1:2], *args.gust[3:4]), strict=False):
            params.setdefault(name, value)
    if args.auto_start_s is not None and args.mission is None:
        raise UsageError("--auto-start-s starts the preloaded mission: give --mission FILE")
    if args.mission is not None:
        from cvpp_sitl.autopilot.mission import load_mission

        load_mission(args.mission)  # a bad file is a one-line error before anything starts
    signing_key = None if args.signing_key is None else parse_key(args.signing_key)
    argv = redacted_argv(sys.argv)
    config = RunConfig(links=links, speedup=args.speedup, seed=args.seed, home=home,
                       fault=fault, omega0=args.omega0, duration_s=args.duration_s,
                       params_file=params_file(args),
                       params_create=args.params_create or args.params is None,
                       sysid=sysid, params=params, command_line=tuple(argv),
                       mission=args.mission, auto_start_s=args.auto_start_s,
                       mismatch=mismatch_params(args), signing_key=signing_key,
                       fault_knowledge=args.fault_knowledge)
    initial_params(config)  # a bad parameter file or value: one line, before any log exists
    prefix = "cvpp-sitl" if args.instance is None else f"cvpp-sitl-i{args.instance}"
    log_path = (None if (args.log or "").lower() == "none"
                else (args.log or default_log_path(prefix=prefix)))
    recorder = None
    if log_path is not None:
        check_new_log(log_path)
        recorder = Recorder(log_path, tlog=True, metadata={
            "command": "run", "command_line": " ".join(argv), "seed": str(args.seed),
            "speedup": str(args.speedup), "links": ",".join(links), "home": str(home),
        })
    try:
        return Runtime(config, recorder=recorder, transport=transport)
    except BaseException as err:  # Ctrl-C while booting too: leave a complete log behind
        if recorder is not None:
            recorder.close()
        if isinstance(err, ValueError):  # a ParamError, or a mission the vehicle refuses
            raise UsageError(str(err)) from None
        raise


def run(args) -> int:
    # Open the links first and heartbeat while the vehicle is built (the H∞ design and the
    # compiled kernels take a second or more): ground stations see the vehicle at once.
    from cvpp_sitl.autopilot.paramstore import check_speedup
    from cvpp_sitl.sim.boot import BootHeartbeat, boot_sysid
    from cvpp_sitl.sim.transport import Transport

    if args.speedup is not None:
        check_speedup(args.speedup)  # ValueError: one line, before any socket opens
    links = instance_links(tuple(args.link or ()), args.instance)
    try:
        transport = Transport(links)
    except OSError as err:
        raise UsageError(str(err)) from None
    # A stop signal at any time from here is one clean stop (a Ctrl-C while the vehicle is
    # built, a second one from a supervisor or a terminal's process group: the log closes
    # complete and the exit code is 0; tests/test_stop_signals.py).
    box: list = []
    stop = None
    try:
        stop = _StopSignals(lambda: box[0].request_stop() if box else None)
        with BootHeartbeat(transport, sysid=boot_sysid(instance_sysid(args), params_file(args))):
            runtime = build_runtime(args, transport=transport)
    except BaseException:
        if stop is not None:
            stop.restore()
        transport.close()  # (also when called off the main thread: no signal handlers there)
        raise
    box.append(runtime)
    runtime.stop_requested = runtime.stop_requested or stop.asked
    try:
        return _fly(runtime, args)
    finally:
        stop.restore()


class _StopSignals:
    """SIGINT, SIGTERM and SIGHUP call ``on_stop`` (and set ``asked``) until :meth:`restore`."""

    def __init__(self, on_stop) -> None:
        from cvpp_sitl.sim.pacing import STOP_SIGNALS

        self.asked = False
        self._on_stop = on_stop
        self._old = {sig: signal.signal(sig, self._handle) for sig in STOP_SIGNALS}

    def _handle(self, *_args) -> None:
        self.asked = True
        self._on_stop()

    def restore(self) -> None:
        for sig, handler in self._old.items():
            signal.signal(sig, handler)
        self._old = {}


def _fly(runtime, args) -> int:
    from cvpp_sitl.apps.kernels import after_launch
    from cvpp_sitl.logs.tlog import tlog_path_for

    print(runtime.connection_help(), flush=True)

    kernels_line = after_launch()  # no build of the kernels yet: one starts in the background
    if kernels_line:
        print(kernels_line, flush=True)
    if runtime.recorder is not None:
        if runtime.recorder.error is None:
            print(f"  flight log: {runtime.recorder.path} (MAVLink telemetry log: "
                  f"{tlog_path_for(runtime.recorder.path)})", flush=True)
        else:
            print(f"  no flight log: {runtime.recorder.error}", flush=True)
    terminal = None if args.quiet else _Terminal(runtime)
    try:
        summary = runtime.run(install_signals=False)  # the command handles them (run)
    finally:
        if terminal is not None:
            terminal.finish()
    print(f"stopped at {summary['sim_time_s']:.1f} s simulated; "
          f"{summary['overruns']} pacing overruns", flush=True)
    return 0


class _Terminal:
    """The live status line (rewritten in place on a terminal, a line every 10 s in a pipe)
    and each STATUSTEXT as it is sent (sim/status.py builds the lines)."""

    def __init__(self, runtime) -> None:
        from cvpp_sitl.sim.status import StatusLine, format_text

        self._tty = sys.stdout.isatty()
        self._line = StatusLine(interval_s=1.0 if self._tty else 10.0)
        self._format_text = format_text
        self._shown = False
        runtime.step_hooks.append(self._on_step)
        runtime.text_listeners.append(self._on_text)

    def _write(self, text: str) -> None:
        try:
            sys.stdout.write(text)
            sys.stdout.flush()
        except (OSError, ValueError):  # a closed pipe: the vehicle keeps flying
            pass

    def _on_step(self, runtime) -> None:
        line = self._line.sample(runtime)
        if line is None:
            return
        if self._tty:
            self._write("\r\x1b[2K" + line)
            self._shown = True
        else:
            self._write(line + "\n")

    def _on_text(self, now_us: int, severity: int, text: str) -> None:
        prefix = "\r\x1b[2K" if self._tty and self._shown else ""
        self._write(prefix + self._format_text(now_us, severity, text) + "\n")
        if self._tty and self._shown:
            self._write(self._line.text)

    def finish(self) -> None:
        if self._tty and self._shown:
            self._write("\n")
