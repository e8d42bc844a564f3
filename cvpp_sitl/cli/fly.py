"""``cvpp-sitl fly MISSION``: fly a mission headless, as fast as the machine allows.

The same onboard side as ``cvpp-sitl run`` (controller, estimator, commander, mission executor),
without MAVLink. Defaults: experiment 1's ω0 = 707.7 rad/s, the 10 Hz servo lag, the flight
controller's sensors (IMU, GPS, barometer, magnetometer) and EKF (``--noise`` = the paper's 20 dB
on the full state, ``--sensors state`` the true state, for reproducing the paper), a 60 s hover
hold after take-off to measure the self-spin rate, and a flight log under ``logs/``. ``--json``
prints one JSON object.
"""

from __future__ import annotations

import argparse
import dataclasses
import datetime as _dt
import json
import math
import sys
from pathlib import Path

from . import UsageError, add_fault_options, fault_spec, finite_float, omega0_arg, prop_arg


def snr_arg(text: str) -> float:
    """argparse type for ``--snr-db``: a number of dB, or ``inf`` (no noise)."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"expected a number of dB or 'inf', got {text!r}") from None
    if math.isnan(value):
        raise argparse.ArgumentTypeError("expected a number of dB or 'inf', got nan")
    return value


def add_common_vehicle_options(p: argparse.ArgumentParser, *, sensors: str = "avionics",
                               snr_db: float = math.inf, wind: bool = True) -> None:
    """Options shared by ``fly`` and ``montecarlo``: sensors and noise, servo lag, rates,
    vehicle file. ``sensors`` and ``snr_db`` are the command's defaults."""
    p.add_argument("--sensors", choices=("avionics", "state"), default=None,
                   help="what the flight controller measures: 'avionics' the IMU, GPS, baro "
                        "and magnetometer with the onboard EKF (docs/sensors.md), 'state' the "
                        f"paper's noisy full state (default {sensors}; --noise/--snr-db imply "
                        "'state')")
    p.add_argument("--snr-db", type=snr_arg, default=None, metavar="DB",
                   help="the paper's measurement noise as SNR in dB on the full state (σ = "
                        "A·10^(−SNR/20) per state group, NoiseParams; implies --sensors state); "
                        f"inf = the true state (default {snr_db:g})")
    p.add_argument("--noise", action="store_true", help="the paper's 20 dB noise (--snr-db 20)")
    p.set_defaults(default_sensors=sensors, default_snr_db=snr_db)
    p.add_argument("--servo-hz", type=finite_float, default=None, metavar="HZ",
                   help="pitch-servo lag cut-off [Hz] (default: the vehicle's, 10; 0 = ideal)")
    p.add_argument("--control-hz", type=int, choices=(250, 500), default=250,
                   help="controller rate (default 250 Hz; physics runs at 1000 Hz)")
    p.add_argument("--vehicle", metavar="TOML", help="vehicle override file ([vehicle] table)")
    if wind:
        from .world import add_mismatch_option, add_wind_options

        add_wind_options(p)
        add_mismatch_option(p)


def build_vehicle_and_noise(args):
    from cvpp_sitl.model.params import NoiseParams, VehicleParams, load_toml, replace

    vehicle = load_toml(args.vehicle) if args.vehicle else VehicleParams()
    if args.servo_hz is not None:
        vehicle = replace(vehicle, servo_cutoff_hz=args.servo_hz)
    snr = 20.0 if args.noise else args.snr_db
    sensors = args.sensors
    if snr is not None:
        if sensors == "avionics" and math.isfinite(snr):
            raise UsageError("--noise / --snr-db is the paper's full-state noise: it goes with "
                             "--sensors state, not avionics")
        sensors = sensors or "state"
    sensors = sensors or args.default_sensors
    if snr is None:
        snr = args.default_snr_db if sensors == "state" else math.inf
    args.sensors_resolved = sensors
    return vehicle, NoiseParams(snr_db=snr)


def add_parser(subparsers) -> argparse.ArgumentParser:
    p = subparsers.add_parser(
        "fly", help="fly a mission headless, as fast as the machine allows",
        description=__doc__.splitlines()[0],
    )
    p.add_argument("mission", help="QGC .plan or QGC WPL 110 mission file")
    p.add_argument("--stuck-prop", type=prop_arg, metavar="N", help="stuck propeller 1..4")
    p.add_argument("--stuck-angle", type=finite_float, metavar="RAD",
                   help="stuck pitch c [rad]; may be left out with --fault-at-s (frozen where "
                        "it is)")
    p.add_argument("--fault-at-s", type=finite_float, metavar="S",
                   help="inject the fault at this simulated time (default: from the start)")
    p.add_argument("--omega0", type=omega0_arg, default=707.7, metavar="RAD_S|auto",
                   help="central motor speed [rad/s] (default 707.7), or 'auto' (minimise |r*|)")
    p.add_argument("--hover-s", type=finite_float, default=60.0, metavar="S",
                   help="hover hold after take-off, where the yaw rate is measured (default 60; "
                        "0 = none)")
    p.add_argument("--seed", type=int, default=0, help="noise seed (default 0)")
    p.add_argument("--max-time-s", type=finite_float, default=600.0, metavar="S",
                   help="give up after this much simulated time (default 600)")
    add_common_vehicle_options(p)
    p.add_argument("--log", metavar="PATH",
                   help="MCAP flight log (default: a new file under logs/)")
    p.add_argument("--no-log", action="store_true", help="do not write a flight log")
    p.add_argument("--plot", metavar="PNG", help="draw Fig. 5 (track) and Fig. 6 (states)")
    p.add_argument("--plot-fdi", metavar="PNG",
                   help="draw the fault detector's residuals around the injection (needs the "
                        "log and --fault-knowledge detect)")
    p.add_argument("--json", action="store_true", help="print one JSON object on stdout")
    add_fault_options(p, knowledge_default="detect")
    p.set_defaults(func=run)
    return p


def default_log_path(prefix: str = "fly") -> Path:
    """A new file under ./logs/ named by the UTC time (never overwrites)."""
    stamp = _dt.datetime.now(_dt.UTC).strftime("%Y%m%d-%H%M%S")
    base = Path("logs") / f"{prefix}-{stamp}"
    path = base.with_suffix(".mcap")
    n = 1
    while path.exists():
        path = Path(f"{base}-{n}.mcap")
        n += 1
    return path


def run(args: argparse.Namespace) -> int:
    from cvpp_sitl.apps.flight import FlightOptions, fly, plot_flight
    from cvpp_sitl.autopilot.mission import load_mission
    from cvpp_sitl.model.params import FaultSpec, SimParams

    if args.fault_at_s is not None and args.stuck_prop is None:
        raise UsageError("--fault-at-s needs --stuck-prop (which propeller to stick)")
    if args.log and args.no_log:
        raise UsageError("--log and --no-log exclude each other")
    from .world import mismatch_params, wind_params

    mission = load_mission(args.mission)
    vehicle, noise = build_vehicle_and_noise(args)
    if args.stuck_angle is not None and args.stuck_prop is None:
        raise UsageError("--stuck-angle needs --stuck-prop (which propeller is stuck)")
    fault = fault_spec(args, from_start=False)
    options = FlightOptions(omega0=args.omega0, fault=fault, fault_at_s=args.fault_at_s,
                            hover_s=args.hover_s, max_time_s=args.max_time_s, seed=args.seed,
                            sensors=args.sensors_resolved, mismatch=mismatch_params(args),
                            fault_knowledge=args.fault_knowledge)
    wind = wind_params(args)
    sim = SimParams(control_hz=args.control_hz, noise=noise, wind=wind)
    if fault is not None:
        fault.check_angle(vehicle)
    recorder = None
    if not args.no_log:
        from cvpp_sitl.logs.recorder import Recorder

        from .run import check_new_log

        path = Path(args.log) if args.log else default_log_path("fly")
        check_new_log(path)
        recorder = Recorder(path, {
            "command": "fly",
            "argv": sys.argv,
            "mission": str(args.mission),
            "options": {k: getattr(options, k) if not isinstance(getattr(options, k), FaultSpec)
                        else getattr(options, k).as_dict()
                        for k in ("omega0", "fault", "fault_at_s", "hover_s", "seed",
                                  "fault_knowledge")},
            "vehicle": dataclasses.asdict(vehicle),
            "noise": dataclasses.asdict(noise),
            "sensors": args.sensors_resolved,
            "wind": dataclasses.asdict(wind),
            "physics_hz": sim.physics_hz,
            "control_hz": sim.control_hz,
        })
        try:
            mission_bytes = Path(args.mission).read_bytes()
            recorder.attach(Path(args.mission).name, mission_bytes,
                            "application/json" if str(args.mission).endswith(".plan")
                            else "text/plain")
        except OSError:
            mission_bytes = b""
        from cvpp_sitl.apps.flight import FLY_CONFIG, fly_config_metadata

        recorder.add_metadata(FLY_CONFIG, fly_config_metadata(  # for replay --resimulate
            mission_bytes.decode("utf-8", "replace"), vehicle=vehicle, sim=sim, options=options))
    try:
        result = fly(mission, vehicle=vehicle, sim=sim, options=options, recorder=recorder)
    finally:
        if recorder is not None:
            recorder.close()
    if recorder is not None and recorder.error:
        print(f"cvpp-sitl fly: warning: {recorder.error}", file=sys.stderr)
    if args.plot:
        plot_flight(result, args.plot)
    if args.plot_fdi:
        if recorder is None:
            raise UsageError("--plot-fdi reads the flight log: leave out --no-log")
        from cvpp_sitl.apps.fdi_plot import plot_fdi

        plot_fdi(recorder.path, args.plot_fdi)
    summary = result.summary()
    if summary.get("hover_yaw_rate_converged") is False:
        print(f"cvpp-sitl fly: warning: the yaw rate has not converged to r* in the hover hold "
              f"(spin-up time constant Iz/(k_gamma |r*|) = "
              f"{summary['spin_up_time_constant_s']:.1f} s): the measured hover yaw rate is not "
              f"r*; use --hover-s {summary['hover_s_needed']:g} or more", file=sys.stderr)
    if args.json:
        print(json.dumps(summary, indent=2))
        return 0
    print(format_text(summary))
    return 0


def _detector_text(s: dict, f) -> str:
    """One line on the onboard detector's figures (fault_knowledge detect)."""
    alarms = f"false alarms {s['false_alarms']}"
    if s["fault_onset_s"] is None:
        return f"fault detector       no fault injected; {alarms}"
    if s["fault_detected_s"] is None:
        return f"fault detector       the fault was not detected; {alarms}"
    iso = ("not isolated" if s["isolated_prop"] is None else
           f"propeller {s['isolated_prop']} isolated after {f(s['isolation_delay_s'], '.3f')} s, "
           f"c = {f(s['estimated_angle_rad'], '.4f')} rad (true {f(s['true_angle_rad'], '.4f')})")
    return (f"fault detector       detected {f(s['detection_delay_s'], '.3f')} s after the "
            f"injection; {iso}; {alarms}")


def format_text(s: dict) -> str:
    def f(v, fmt):
        return "n/a" if v is None else format(v, fmt)

    fault = ("healthy" if s["stuck_prop"] is None else
             f"propeller {s['stuck_prop']} stuck at {s['stuck_angle_rad']:.4f} rad"
             + ("" if s["fault_at_s"] is None else f" from t = {s['fault_at_s']:g} s"))
    noise = ("avionics sensors (IMU, GPS, baro, mag) with the EKF" if s.get("sensors") == "avionics"
             else "true state (no noise)" if s["noise_snr_db"] is None
             else f"{s['noise_snr_db']:g} dB SNR noise on the state")
    lines = [
        f"{fault}; omega0 {s['omega0']} -> {s['omega0_rad_s']:.1f} rad/s; {noise}; "
        f"servo lag {s['servo_cutoff_hz']:g} Hz; control {s['control_hz']} Hz",
        f"mission complete     {s['mission_complete']}   landed {s['landed']}   "
        f"crashed {s['crashed']} "
        f"({f(s['landing_error_m'], '.3f')} m from the landing point)"
        + ("" if not s.get("impact") else
           f"; hit the ground at {s['impact']['down_speed_m_s']:.1f} m/s down, "
           f"{s['impact']['horizontal_speed_m_s']:.1f} m/s sideways, tilted "
           f"{s['impact']['tilt_rad']:.2f} rad"),
        f"tracking on the legs RMSE {f(s['tracking_rmse_m'], '.3f')} m horizontal, "
        f"{f(s['tracking_rmse_3d_m'], '.3f')} m 3-D; max {f(s['max_tracking_error_m'], '.3f')} "
        f"/ {f(s['max_tracking_error_3d_m'], '.3f')} m; whole flight max "
        f"{f(s['max_path_deviation_m'], '.3f')} / {f(s['max_path_deviation_3d_m'], '.3f')} m",
        f"navigation error     {f(s['navigation_error_rms_m'], '.3f')} m RMS (estimate minus "
        f"truth); the estimate tracks the legs to {f(s['estimate_tracking_rmse_3d_m'], '.3f')} m",
        f"hover yaw rate       {f(s['hover_yaw_rate_rad_s'], '+.4f')} rad/s   "
        f"predicted r* {f(s['r_star_rad_s'], '+.4f')} rad/s (eq. (14))"
        + (" NOT CONVERGED (hold too short, see the warning)"
           if s.get("hover_yaw_rate_converged") is False else ""),
    ]
    if s.get("fault_knowledge") == "detect":
        lines.append(_detector_text(s, f))
    if s["fault_altitude_loss_m"] is not None:
        lines.append(f"altitude lost at the fault {s['fault_altitude_loss_m']:.3f} m")
    lines.append(f"simulated {s['sim_time_s']:.1f} s in {s['wall_time_s']:.2f} s wall "
                 f"({s['realtime_factor']:.0f}x real time)")
    if s["log_path"]:
        lines.append(f"log                  {s['log_path']}")
    return "\n".join(lines)
