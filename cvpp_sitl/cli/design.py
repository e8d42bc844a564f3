"""``cvpp-sitl design``: the H∞ designs: weights, achieved γ, gains and closed-loop poles.

Synthesises both laws for the vehicle (python-control, offline) and closes the fault law on the
plant's own linearisation along the spinning trajectory of the given fault (default: experiment
1, propeller 1 stuck at 0.18 rad, ω0 = 707.7 rad/s), with and without the servo lag.
"""

from __future__ import annotations

import argparse
import dataclasses
import json

import numpy as np

from . import finite_float, omega0_arg, prop_arg


def add_parser(subparsers) -> argparse.ArgumentParser:
    p = subparsers.add_parser(
        "design", help="H-inf designs: weights, gamma, gains, closed-loop poles",
        description=__doc__.splitlines()[0],
    )
    p.add_argument("--stuck-prop", type=prop_arg, default=1, metavar="N",
                   help="fault for the closed-loop check (default 1)")
    p.add_argument("--stuck-angle", type=finite_float, default=0.18, metavar="RAD",
                   help="stuck pitch c [rad] (default 0.18)")
    p.add_argument("--omega0", type=omega0_arg, default=707.7, metavar="RAD_S|auto",
                   help="motor speed [rad/s] (default 707.7) or 'auto'")
    p.add_argument("--vehicle", metavar="TOML", help="vehicle override file ([vehicle] table)")
    p.add_argument("--save", metavar="NPZ", help="write the gains (ControllerGains.save)")
    p.add_argument("--json", action="store_true", help="print one JSON object on stdout")
    p.set_defaults(func=run)
    return p


def _poles(ev: np.ndarray) -> list[list[float]]:
    ev = ev[np.lexsort((ev.imag, ev.real))]
    return [[round(float(z.real), 6), round(float(z.imag), 6)] for z in ev]


def _fmt_poles(ev: np.ndarray) -> str:
    ev = ev[np.lexsort((ev.imag, ev.real))]
    out, seen = [], set()
    for z in ev:
        key = (round(z.real, 4), round(abs(z.imag), 4))
        if key in seen:
            continue
        seen.add(key)
        n = int(np.sum((np.abs(ev.real - z.real) < 1e-4) & (np.abs(np.abs(ev.imag)
                                                                     - abs(z.imag)) < 1e-4)))
        if abs(z.imag) > 1e-6:
            text = f"{z.real:.3f}±{abs(z.imag):.3f}j"
            n //= 2
        else:
            text = f"{z.real:.3f}"
        out.append(text + (f" (x{n})" if n > 1 else ""))
    return ", ".join(out)


def compute(vehicle, prop: int, c: float, omega0) -> dict:
    from cvpp_sitl.control import synthesis as sy
    from cvpp_sitl.control.controller import (
        FAULT_STATES,
        HEALTHY_INPUTS,
        HEALTHY_STATES,
        ControllerConfig,
        auto_omega0_rad_s,
    )
    from cvpp_sitl.model import analysis
    from cvpp_sitl.model.params import FaultSpec

    fault = FaultSpec(prop, c)
    fault.check_angle(vehicle)
    w0 = auto_omega0_rad_s(vehicle, fault, ControllerConfig()) if omega0 == "auto" else omega0
    d = sy.design(vehicle)
    eq = analysis.equilibrium(vehicle, prop, c, w0)
    loops = {}
    for lag in (False, True):
        A, names = sy.closed_loop(vehicle, d.gains, prop, c, w0, servo_lag=lag)
        ev, psi_mode = sy.split_poles(A, names)
        loops["with_servo_lag" if lag else "without_servo_lag"] = {
            "poles": ev, "psi_mode": psi_mode}
    A_h, _ = sy.closed_loop(vehicle, d.gains, None, 0.0, w0, servo_lag=True)
    servo = {
        "min_stable_servo_hz_fault": sy.min_stable_servo_hz(vehicle, d.gains, prop, c, w0),
        "min_stable_servo_hz_healthy": sy.min_stable_servo_hz(vehicle, d.gains, None, 0.0, w0),
        "damping_by_servo_hz": {f: sy.servo_loop_margin(vehicle, d.gains, prop, c, w0, f)[1]
                                for f in (2.0, 3.0, 5.0, 10.0, 20.0)},
    }
    return {
        "servo": servo,
        "design": d,
        "omega0_rad_s": w0,
        "equilibrium": eq,
        "loops": loops,
        "healthy_loop_poles": np.linalg.eigvals(A_h),
        "paper_gain": sy.paper_form_gain(vehicle, d.gains, prop, c, w0),
        "rank": sy.controllable_rank(vehicle, prop, c, w0),
        "names": (FAULT_STATES, HEALTHY_STATES, HEALTHY_INPUTS),
    }


def to_json(res: dict, prop: int, c: float) -> dict:
    d = res["design"]
    fs, hs, hi = res["names"]
    out = {
        "weights": d.weights.as_dict(),
        "fault_states": list(fs),
        "healthy_states": list(hs),
        "inputs": list(hi),
        "healthy": {"gamma_min": d.healthy.gamma_min, "gamma": d.healthy.gamma,
                    "hinf_norm": d.healthy.hinf_norm, "poles": _poles(d.healthy.poles),
                    "K": d.healthy.K.round(6).tolist()},
        "fault": {"gamma_min": d.fault.gamma_min, "gamma": d.fault.gamma,
                  "hinf_norm": d.fault.hinf_norm, "poles": _poles(d.fault.poles),
                  "K": d.fault.K.round(6).tolist()},
        "check": {
            "stuck_prop": prop, "stuck_angle_rad": c, "omega0_rad_s": res["omega0_rad_s"],
            "r_star_rad_s": res["equilibrium"].r_star_rad_s,
            "controllability_rank_plant": res["rank"],
            "paper_form_gain_rad": res["paper_gain"].round(6).tolist(),
            "healthy_loop_poles_with_servo_lag": _poles(res["healthy_loop_poles"]),
        },
    }
    for key, loop in res["loops"].items():
        out["check"][f"fault_loop_poles_{key}"] = _poles(loop["poles"])
    out["check"]["psi_mode"] = res["loops"]["with_servo_lag"]["psi_mode"]
    sv = res["servo"]
    out["servo_robustness"] = {
        "min_stable_servo_hz_fault": round(sv["min_stable_servo_hz_fault"], 3),
        "min_stable_servo_hz_healthy": round(sv["min_stable_servo_hz_healthy"], 3),
        "min_damping_ratio_by_servo_hz": {str(k): round(v, 4)
                                          for k, v in sv["damping_by_servo_hz"].items()},
    }
    return out


def run(args: argparse.Namespace) -> int:
    from cvpp_sitl.model.params import VehicleParams, load_toml

    vehicle = load_toml(args.vehicle) if args.vehicle else VehicleParams()
    res = compute(vehicle, args.stuck_prop, args.stuck_angle, args.omega0)
    d = res["design"]
    if args.save:
        d.gains.save(args.save)
    if args.json:
        print(json.dumps(to_json(res, args.stuck_prop, args.stuck_angle), indent=2))
        return 0
    fs, hs, hi = res["names"]
    w = d.weights
    print("H-inf state feedback in force units (v = -K x), gamma-iteration on the Riccati eq.")
    print("weights (bounds; z = x/bound, u/bound; w = input and horizontal-force disturbances):")
    for f in dataclasses.fields(w):
        print(f"  {f.name:22} {getattr(w, f.name):g}")
    for name, r, states in (("healthy (15 states, 4 inputs)", d.healthy, hs),
                            ("fault (13 states, 3 inputs)", d.fault, fs)):
        print(f"{name}: gamma_min {r.gamma_min:.4f}, gamma {r.gamma:.4f}, "
              f"achieved ||T_zw||inf {r.hinf_norm:.4f}")
        print(f"  design-model poles: {_fmt_poles(r.poles)}")
        print(f"  K rows {', '.join(hi[:r.K.shape[0]])}; columns {', '.join(states)}")
        with np.printoptions(precision=3, suppress=True, linewidth=150):
            for row in r.K:
                print("   ", np.array2string(row))
    eq = res["equilibrium"]
    print(f"check on the plant linearisation: propeller {args.stuck_prop} stuck at "
          f"{args.stuck_angle:g} rad, omega0 {res['omega0_rad_s']:.1f} rad/s, "
          f"r* {eq.r_star_rad_s:+.4f} rad/s")
    print(f"  controllability rank of the plant Jacobian {res['rank']} of 12 (10 at r* = 0; "
          "with r* != 0 the r*-couplings make the yaw modes only numerically, weakly, "
          "controllable; the law leaves them out)")
    for key, loop in res["loops"].items():
        print(f"  fault loop {key.replace('_', ' ')}: {_fmt_poles(loop['poles'])}; "
              f"psi mode {loop['psi_mode']}")
    print(f"  healthy loop with servo lag: {_fmt_poles(res['healthy_loop_poles'])}")
    sv = res["servo"]
    print(f"  servo lag: the loop (these gains) is unstable below a servo cut-off of "
          f"{sv['min_stable_servo_hz_fault']:.2f} Hz with the fault, "
          f"{sv['min_stable_servo_hz_healthy']:.2f} Hz healthy; smallest damping ratio at "
          + ", ".join(f"{k:g} Hz {v:.2f}" for k, v in sv["damping_by_servo_hz"].items()))
    print("  the paper's form u_F - u_F* = -K~ T^-1(psi) x (3x10, rad, independent of psi):")
    with np.printoptions(precision=2, suppress=True, linewidth=150):
        for row in res["paper_gain"]:
            print("   ", np.array2string(row))
    if args.save:
        print(f"gains written to {args.save}")
    return 0
