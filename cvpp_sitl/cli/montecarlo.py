"""``cvpp-sitl montecarlo``: the paper's experiment 2, all trials in one batch.

Defaults: 100 trials, roll and pitch uniform in ±1.57 rad, propeller 1 stuck at 0.05 rad,
ω0 = 996.9 rad/s, free air, 10 Hz servo lag, the paper's 20 dB noise (``--snr-db inf``: none).
The success criterion is numeric (paper-notes item 6), printed with every result and set by the
``--*-bound`` options.
"""

from __future__ import annotations

import argparse
import json

from . import UsageError, finite_float, prop_arg
from .fly import add_common_vehicle_options, build_vehicle_and_noise
from .world import gust_arg, turbulence_arg


def add_parser(subparsers) -> argparse.ArgumentParser:
    p = subparsers.add_parser(
        "montecarlo", help="experiment 2: recovery from random initial attitudes (Fig. 7)",
        description=__doc__.splitlines()[0],
    )
    p.add_argument("--trials", type=int, default=100, help="number of trials (default 100)")
    p.add_argument("--seed", type=int, default=0, help="seed of the initial angles and noise")
    p.add_argument("--stuck-prop", type=prop_arg, default=1, metavar="N",
                   help="stuck propeller (default 1)")
    p.add_argument("--stuck-angle", type=finite_float, default=0.05, metavar="RAD",
                   help="stuck pitch c [rad] (default 0.05)")
    p.add_argument("--omega0", type=finite_float, default=996.9, metavar="RAD_S",
                   help="central motor speed [rad/s] (default 996.9)")
    p.add_argument("--max-angle", type=finite_float, default=1.57, metavar="RAD",
                   help="initial roll and pitch are uniform in ±this (default 1.57)")
    p.add_argument("--max-rate", type=finite_float, default=0.5, metavar="RAD_S",
                   help="initial p, q, r uniform in ±this (default 0.5; the paper: 0)")
    p.add_argument("--max-speed", type=finite_float, default=1.0, metavar="M_S",
                   help="initial velocity uniform in ±this per axis (default 1; the paper: 0)")
    p.add_argument("--max-wind", type=finite_float, default=0.0, metavar="M_S",
                   help="mean wind per trial, speed uniform in [0, this], direction uniform "
                        "(default 0)")
    p.add_argument("--turbulence", type=turbulence_arg, default=0.0, metavar="LEVEL|W20",
                   help="Dryden turbulence on every trial: light, moderate, severe or W20 [m/s]")
    p.add_argument("--gust", type=gust_arg, metavar="PEAK[,DUR_S[,START_S]]",
                   help="a 1-cosine gust along each trial's mean wind (east without one): peak "
                        "[m/s], duration (1 s), start (1 s)")
    p.add_argument("--servo-hz-range", type=_range_arg, metavar="LO,HI",
                   help="servo cut-off per trial, uniform in [LO, HI] Hz (the plant only)")
    p.add_argument("--mismatch", type=finite_float, default=0.0, metavar="FRAC",
                   help="plant mass, inertia, k1..k4 each uniform in (1 ± FRAC) x nominal; the "
                        "onboard side keeps the nominal values (default 0)")
    p.add_argument("--settle-s", type=finite_float, default=5.0, metavar="S",
                   help="criterion: evaluated at this time (default 5)")
    p.add_argument("--tilt-bound", type=finite_float, default=0.05, metavar="RAD",
                   help="criterion: tilt of body z from vertical below this (default 0.05)")
    p.add_argument("--rate-bound", type=finite_float, default=0.1, metavar="RAD_S",
                   help="criterion: |p| and |q| below this (default 0.1)")
    p.add_argument("--position-bound", type=finite_float, default=0.5, metavar="M",
                   help="criterion: distance to the target below this (default 0.5)")
    add_common_vehicle_options(p, sensors="state", snr_db=20.0, wind=False)
    p.add_argument("--plot", metavar="PNG", help="draw Fig. 7")
    p.add_argument("--log", metavar="PATH",
                   help="write an MCAP log: the options and criterion as metadata, one "
                        "/montecarlo/trial message per trial (initial attitude, outcome)")
    p.add_argument("--json", action="store_true", help="print one JSON object on stdout")
    p.set_defaults(func=run)
    return p


def run(args: argparse.Namespace) -> int:
    from cvpp_sitl.apps import montecarlo as mc
    from cvpp_sitl.model.params import FaultSpec

    criterion = mc.SuccessCriterion(settle_s=args.settle_s, tilt_rad=args.tilt_bound,
                                    rate_rad_s=args.rate_bound, position_m=args.position_bound)
    opt = mc.MonteCarloOptions(trials=args.trials, seed=args.seed, prop=args.stuck_prop,
                               stuck_angle_rad=args.stuck_angle, omega0_rad_s=args.omega0,
                               max_angle_rad=args.max_angle, max_rate_rad_s=args.max_rate,
                               max_speed_m_s=args.max_speed, max_wind_m_s=args.max_wind,
                               turbulence_w20_m_s=args.turbulence,
                               servo_hz_range=args.servo_hz_range, mismatch=args.mismatch,
                               **_gust(args.gust), criterion=criterion)
    vehicle, noise = build_vehicle_and_noise(args)
    if args.sensors_resolved != "state":
        raise UsageError("montecarlo starts every trial in free air, tumbling: the avionics "
                         "suite needs a ground alignment; it runs the paper's full-state sensors "
                         "(--sensors state, 20 dB by default)")
    FaultSpec(opt.prop, opt.stuck_angle_rad).check_angle(vehicle)
    progress, close = mc.tqdm_progress()
    try:
        result = mc.run(opt, vehicle=vehicle, noise=noise, control_hz=args.control_hz,
                        progress=progress)
    finally:
        close()
    if args.plot:
        mc.plot(result, args.plot)
    s = result.summary()
    if args.log:
        _write_log(args.log, result, s)
    if args.json:
        print(json.dumps(s, indent=2))
        return 0
    noise_text = "no noise" if s["noise_snr_db"] is None else f"{s['noise_snr_db']:g} dB noise"
    print(f"{s['trials']} trials: propeller {s['stuck_prop']} stuck at "
          f"{s['stuck_angle_rad']:g} rad, omega0 {s['omega0_rad_s']:g} rad/s, initial roll and "
          f"pitch uniform in +-{s['max_angle_rad']:g} rad, free air, {noise_text}")
    print(f"criterion: {s['criterion']['text']}")
    lo, hi = s["success_rate_ci95_wilson"]
    print(f"success {s['successes']}/{s['trials']} = {100 * s['success_rate']:.1f} % "
          f"(95 % confidence interval {100 * lo:.1f}..{100 * hi:.1f} %, Wilson)   (paper: 95 %)")
    print(f"harder than the paper: initial rates ±{s['max_rate_rad_s']:g} rad/s, velocity "
          f"±{s['max_speed_m_s']:g} m/s, estimator from its first measurement"
          + (f", wind up to {s['max_wind_m_s']:g} m/s" if s["max_wind_m_s"] else "")
          + (f", turbulence W20 {s['turbulence_w20_m_s']:g} m/s" if s["turbulence_w20_m_s"]
             else "")
          + (f", servo {s['servo_hz_range'][0]:g}..{s['servo_hz_range'][1]:g} Hz"
             if s["servo_hz_range"] else "")
          + (f", plant mismatch ±{100 * s['mismatch']:g} %" if s["mismatch"] else "")
          + (f", a {s['gust']['peak_m_s']:g} m/s gust" if s["gust"] else ""))
    for fail in s["failures"][:10]:
        print(f"  not recovered: roll0 {fail['roll0_rad']:+.3f} pitch0 {fail['pitch0_rad']:+.3f}"
              f" -> tilt {fail['tilt_rad']:.3f} rad, {fail['distance_m']:.3f} m")
    print(f"wall time {s['wall_time_s']:.2f} s for all trials in one batch "
          f"(+{s['setup_wall_time_s']:.2f} s setup: gains, kernels)")
    return 0


def _gust(values) -> dict:
    if not values:
        return {}
    if len(values) > 3:
        raise UsageError("montecarlo --gust takes PEAK[,DURATION_S[,START_S]]")
    return dict(zip(("gust_m_s", "gust_s", "gust_start_s"), values, strict=False))


def _range_arg(text: str) -> tuple[float, float]:
    try:
        lo, hi = (float(v) for v in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected LO,HI, got {text!r}") from None
    return lo, hi


def _write_log(path: str, result, summary: dict) -> None:
    """The montecarlo log: metadata (options, criterion, figures) and one message per trial."""
    import sys

    from cvpp_sitl.logs.recorder import Recorder

    meta = {k: v for k, v in summary.items() if k != "failures"}
    with Recorder(path, metadata={"command": "montecarlo",
                                  "command_line": " ".join(sys.argv)}) as rec:
        rec.add_metadata("montecarlo", meta)
        topic = rec.topic("/montecarlo/trial")
        t_us = round(result.sim_time_s * 1e6)
        for i in range(result.trials):
            rec.write(topic, t_us, {
                "trial": i, "roll0_rad": float(result.roll0_rad[i]),
                "pitch0_rad": float(result.pitch0_rad[i]), "success": bool(result.success[i]),
                "final_tilt_rad": float(result.final_tilt_rad[i]),
                "final_rate_rad_s": float(result.final_rate_rad_s[i]),
                "final_distance_m": float(result.final_distance_m[i])})
    if rec.error is not None:
        raise ValueError(rec.error)
