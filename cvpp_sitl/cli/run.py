"""``cvpp-sitl run``: the real-time MAVLink vehicle (the product's main job)."""

from __future__ import annotations

import math
import sys

from . import UsageError, add_fault_options, fault_spec, finite_float, omega0_arg, prop_arg


def add_parser(subparsers) -> None:
    p = subparsers.add_parser(
        "run", help="run the emulated vehicle on MAVLink links (QGroundControl, MAVProxy, MAVSDK)",
        description="Run the CVPP quadcopter SITL in real time (or --speedup X) on MAVLink links.")
    p.add_argument("--link", action="append", metavar="URL",
                   help="udpout:HOST:PORT, udpin:HOST:PORT or tcpin:HOST:PORT (repeatable; "
                        "default: udpout:127.0.0.1:14550 and udpout:127.0.0.1:14540)")
    p.add_argument("--speedup", type=finite_float, default=1.0,
                   help="simulated seconds per wall second; 0 = as fast as possible (default 1)")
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
    p.add_argument("--params", metavar="FILE",
                   help="parameter file: loaded at start if it exists, written on "
                        "MAV_CMD_PREFLIGHT_STORAGE (MAVProxy: param save)")
    p.add_argument("--param", action="append", metavar="NAME=VALUE", default=[],
                   help="set a parameter at start (repeatable), e.g. SYS_FAILURE_EN=1")
    p.add_argument("--sysid", type=int, default=1, help="MAVLink system id (default 1)")
    p.add_argument("--mission", metavar="FILE",
                   help="QGC .plan or QGC WPL 110 mission, loaded at start as if a ground station "
                        "had uploaded it (ground stations download it as usual)")
    p.add_argument("--auto-start-s", type=finite_float, metavar="S",
                   help="arm and start the --mission at this simulated time, as a script would "
                        "(inputs fixed in simulated time: the flight is the same at any speedup)")
    add_fault_options(p, knowledge_default=None)
    p.set_defaults(func=run)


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
    from cvpp_sitl.logs.recorder import Recorder, default_log_path
    from cvpp_sitl.model.frames import PX4_DEFAULT_HOME, parse_home
    from cvpp_sitl.sim.runtime import RunConfig, Runtime
    from cvpp_sitl.sim.transport import DEFAULT_LINKS, parse_url

    if not 1 <= args.sysid <= 255:
        raise UsageError(f"--sysid must be 1..255, got {args.sysid}")
    links = tuple(args.link) if args.link else DEFAULT_LINKS
    for url in links:
        parse_url(url)  # ValueError with a sentence for a bad URL
    home = parse_home(args.home) if args.home else PX4_DEFAULT_HOME
    fault = fault_spec(args, from_start=True)
    params = dict(_parse_param(t) for t in args.param)
    if args.auto_start_s is not None and args.mission is None:
        raise UsageError("--auto-start-s starts the preloaded mission: give --mission FILE")
    if args.mission is not None:
        from cvpp_sitl.autopilot.mission import load_mission

        load_mission(args.mission)  # a bad file is a one-line error before anything starts
    config = RunConfig(links=links, speedup=args.speedup, seed=args.seed, home=home,
                       fault=fault, omega0=args.omega0, duration_s=args.duration_s,
                       params_file=args.params, sysid=args.sysid, params=params,
                       command_line=tuple(sys.argv), mission=args.mission,
                       auto_start_s=args.auto_start_s, fault_knowledge=args.fault_knowledge)
    log_path = None if (args.log or "").lower() == "none" else (args.log or default_log_path())
    recorder = None
    if log_path is not None:
        recorder = Recorder(log_path, metadata={
            "command": "run", "command_line": " ".join(sys.argv), "seed": str(args.seed),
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
    from cvpp_sitl.sim.boot import BootHeartbeat
    from cvpp_sitl.sim.transport import DEFAULT_LINKS, Transport

    links = tuple(args.link) if args.link else DEFAULT_LINKS
    try:
        transport = Transport(links)
    except OSError as err:
        raise UsageError(str(err)) from None
    try:
        with BootHeartbeat(transport, sysid=args.sysid if 1 <= args.sysid <= 255 else 1):
            runtime = build_runtime(args, transport=transport)
    except BaseException:
        transport.close()
        raise
    print(runtime.connection_help(), flush=True)
    if runtime.recorder is not None:
        if runtime.recorder.error is None:
            print(f"  flight log: {runtime.recorder.path}", flush=True)
        else:
            print(f"  no flight log: {runtime.recorder.error}", flush=True)
    summary = runtime.run()
    print(f"stopped at {summary['sim_time_s']:.1f} s simulated; "
          f"{summary['overruns']} pacing overruns", flush=True)
    return 0
