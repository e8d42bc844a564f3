"""``cvpp-sitl montecarlo``: the paper's experiment 2 in one batch, or random faults on a mission.

Experiment 2 (default): 100 trials, roll and pitch uniform in ±1.57 rad, propeller 1 stuck at
0.05 rad, ω0 = 996.9 rad/s, free air, 10 Hz servo lag, the paper's 20 dB noise (``--snr-db inf``:
none). The success criterion is numeric (paper-notes item 6), printed with every result and set
by the ``--*-bound`` options. With ``--fault-knowledge detect`` (the default) the onboard
detector has to find the fault, and the same trials also run with ``oracle`` (the paper's
assumption), side by side.

``--mission FILE``: each trial flies the mission and one random fault strikes at a random point
of its legs (``apps/fault_campaign.py``), with ``detect`` and ``oracle`` on the same trials,
spread over ``--jobs`` processes: detection delays, isolation accuracy, angle error, survival.
"""

from __future__ import annotations

import argparse
import json

from . import UsageError, add_fault_options, finite_float, prop_arg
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
    p.add_argument("--omega0", type=finite_float, default=None, metavar="RAD_S",
                   help="central motor speed [rad/s] (default 996.9; 707.7 with --mission)")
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
    # --- fault kinds, fault knowledge, random faults, mission campaigns (issue 9) ----------
    add_fault_options(p, knowledge_default="detect")
    p.add_argument("--onset-s", type=finite_float, default=0.0, metavar="S",
                   help="experiment 2: inject the fault at this time (default 0: from the start)")
    p.add_argument("--random-faults", action="store_true",
                   help="experiment 2: draw each trial's propeller, kind (jam, jam-at, runaway), "
                        "angle (admissible range) and onset (uniform over --max-onset-s)")
    p.add_argument("--max-onset-s", type=finite_float, default=2.0, metavar="S",
                   help="with --random-faults: onsets uniform over [0, S] (default 2)")
    p.add_argument("--mission", metavar="FILE",
                   help="random mid-flight faults on this mission (QGC .plan or WPL 110), "
                        "detect and oracle side by side, instead of experiment 2")
    p.add_argument("--jobs", type=int, default=2,
                   help="with --mission: processes flying the trials (default 2)")
    p.add_argument("--servo-feedback", action="store_true",
                   help="with --mission: the servos report their position (FDI_SERVO_FB)")
    p.add_argument("--out", metavar="JSON",
                   help="with --mission: write every trial's figures to this file")
    p.add_argument("--healthy-hours", type=finite_float, metavar="H",
                   help="instead: the false-alarm soak, H simulated hours of healthy GUIDED "
                        "flight with random targets, wind, gusts and kicks (apps/fdi_soak.py)")
    p.set_defaults(func=run)
    return p


def run(args: argparse.Namespace) -> int:
    from cvpp_sitl.apps import montecarlo as mc
    from cvpp_sitl.model.params import FaultSpec

    if args.healthy_hours is not None:
        return run_soak(args)
    if args.mission is not None:
        return run_campaign(args)
    if args.jobs != 2 or args.servo_feedback or args.out:
        raise UsageError("--jobs, --servo-feedback and --out go with --mission")
    criterion = mc.SuccessCriterion(settle_s=args.settle_s, tilt_rad=args.tilt_bound,
                                    rate_rad_s=args.rate_bound, position_m=args.position_bound)
    kind = args.fault_kind or "jam-at"
    opt = mc.MonteCarloOptions(trials=args.trials, seed=args.seed, prop=args.stuck_prop,
                               stuck_angle_rad=args.stuck_angle,
                               omega0_rad_s=996.9 if args.omega0 is None else args.omega0,
                               max_angle_rad=args.max_angle, max_rate_rad_s=args.max_rate,
                               max_speed_m_s=args.max_speed, max_wind_m_s=args.max_wind,
                               turbulence_w20_m_s=args.turbulence,
                               servo_hz_range=args.servo_hz_range, mismatch=args.mismatch,
                               **_gust(args.gust), criterion=criterion,
                               fault_kind=kind, onset_s=args.onset_s,
                               random_faults=args.random_faults, max_onset_s=args.max_onset_s)
    vehicle, noise = build_vehicle_and_noise(args)
    if args.sensors_resolved != "state":
        raise UsageError("montecarlo starts every trial in free air, tumbling: the avionics "
                         "suite needs a ground alignment; it runs the paper's full-state sensors "
                         "(--sensors state, 20 dB by default)")
    FaultSpec(opt.prop, opt.stuck_angle_rad).check_angle(vehicle)
    progress, close = mc.tqdm_progress()
    try:
        result = mc.run(opt, vehicle=vehicle, noise=noise, control_hz=args.control_hz,
                        progress=progress, knowledge=args.fault_knowledge,
                        compare=args.fault_knowledge == "detect")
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
          f"(95 % confidence interval {100 * lo:.1f}..{100 * hi:.1f} %, Wilson)   (paper: 95 %) "
          f"with fault knowledge {s['fault_knowledge']}")
    if "oracle" in s and s["fault_knowledge"] == "detect":
        d = s["detector"]
        print(f"  same trials with oracle: {s['oracle']['successes']}/{s['trials']}; detector: "
              f"delay p50 {d['detection_delay_p50_s']} s, p99 {d['detection_delay_p99_s']} s, "
              f"isolation right {100 * d['isolation_accuracy']:.1f} %, false alarms "
              f"{d['false_alarms']}")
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


def run_campaign(args: argparse.Namespace) -> int:
    """``--mission``: random mid-flight faults, detect and oracle side by side."""
    import json

    from cvpp_sitl.apps import fault_campaign as fc
    from cvpp_sitl.apps.montecarlo import tqdm_progress
    from cvpp_sitl.autopilot.mission import load_mission

    load_mission(args.mission)  # a bad file is a one-line error before anything starts
    vehicle, noise = build_vehicle_and_noise(args)
    kinds = (args.fault_kind,) if args.fault_kind else ("jam", "jam-at", "runaway")
    knowledge = ("detect", "oracle") if args.fault_knowledge == "detect" else ("oracle",)
    opt = fc.CampaignOptions(trials=args.trials, seed=args.seed, kinds=kinds,
                             omega0_rad_s=707.7 if args.omega0 is None else args.omega0,
                             snr_db=noise.snr_db, sensors=args.sensors_resolved,
                             servo_feedback=args.servo_feedback,
                             knowledge=knowledge, jobs=args.jobs, mission=args.mission)
    progress, close = tqdm_progress("flights")
    try:
        result = fc.run(opt, vehicle=vehicle, progress=progress)
    finally:
        close()
    s = result.summary()
    if args.out:
        with open(args.out, "w") as f:
            json.dump({"summary": s, "trials": result.trials}, f, indent=1)
    if args.json:
        print(json.dumps(s, indent=2))
        return 0
    noise_text = _sensors_text(opt.sensors, opt.snr_db)
    print(f"{s['trials']} random faults on {s['mission']} ({', '.join(kinds)}; onset uniform "
          f"over {s['legs_s']:g} s of legs), omega0 {opt.omega0_rad_s:g} rad/s, {noise_text}"
          + (", servo feedback" if opt.servo_feedback else ""))
    for k in knowledge:
        print(f"survival with {k}: {s[k + '_survived']}/{s['trials']} = "
              f"{100 * s[k + '_survival']:.1f} %")
    if "detect" in s:
        d = s["detect"]
        print(f"detection delay p50 {d['detection_delay_p50_s']} s, p90 "
              f"{d['detection_delay_p90_s']} s, p99 {d['detection_delay_p99_s']} s; isolation "
              f"right {100 * d['isolation_accuracy']:.1f} %; |c estimate - c| p99 "
              f"{d['angle_error_p99_rad']} rad; false alarms {d['false_alarms']}")
    print(f"wall time {s['wall_time_s']:.0f} s on {opt.jobs} processes")
    return 0


def _sensors_text(sensors: str, snr_db: float) -> str:
    """What the flight controller measures, for a summary line."""
    import math

    if sensors == "avionics":
        return "the flight controller's sensors and EKF"
    return "no noise" if not math.isfinite(snr_db) else f"{snr_db:g} dB noise"


def run_soak(args: argparse.Namespace) -> int:
    """``--healthy-hours``: the detector's false alarms over hours of healthy flight."""
    import json

    from cvpp_sitl.apps import fdi_soak
    from cvpp_sitl.apps.montecarlo import tqdm_progress

    vehicle, noise = build_vehicle_and_noise(args)
    opt = fdi_soak.SoakOptions(hours=args.healthy_hours, seed=args.seed, jobs=args.jobs,
                               snr_db=noise.snr_db, sensors=args.sensors_resolved,
                               omega0_rad_s=707.7 if args.omega0 is None else args.omega0)
    progress, close = tqdm_progress("segments")
    try:
        s = fdi_soak.run(opt, vehicle=vehicle, progress=progress)
    finally:
        close()
    if args.json:
        print(json.dumps(s, indent=2))
        return 0
    noise_text = _sensors_text(opt.sensors, opt.snr_db)
    print(f"{s['flying_hours']:.2f} h of healthy flight ({s['segments']} segments, {noise_text}, "
          f"wind {opt.wind_m_s:g} m/s, gusts {opt.gust_std_m_s:g} m/s, {s['kicks']} kicks): "
          f"{s['false_alarms']} false alarms, {s['false_isolations']} false isolations, "
          f"{s['crashes']} crashes")
    print(f"largest residual {s['max_residual_sigma']:.2f} sigma (detection at "
          f"{s['detect_sigma']:g}), largest likelihood ratio {s['max_llr']:.1f} (suspicion at "
          f"{s['suspect_llr']:g}); wall time {s['wall_time_s']:.0f} s")
    return 0
