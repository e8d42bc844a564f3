"""``cvpp-sitl analyze``: equilibrium, intervals, controllability and the paper-vs-ours figures.

Defaults are the paper's experiment 1 (propeller 1 stuck at 0.18 rad, ω0 = 707.7 rad/s).
Prints a table, or with ``--json`` one JSON object (unit-suffixed keys); ``--plot PNG`` draws
Fig. 3 (r* against ω0 for several stuck angles) from our numbers. Bad input: one line on
stderr naming the allowed range, exit code 2.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import textwrap

from cvpp_sitl.model import analysis
from cvpp_sitl.model.params import VehicleParams, load_toml

DEFAULT_PROP = 1
DEFAULT_STUCK_ANGLE_RAD = 0.18
DEFAULT_OMEGA0_RAD_S = 707.7
# Stuck angles drawn in Fig. 3 [deg] (the paper labels its curves in degrees); those below
# c_min are left out, α_sat is added.
FIG3_ANGLES_DEG = (-8.0, -4.0, 0.0, 3.0, 4.57, 6.0, 10.0, 14.0)


def add_parser(subparsers) -> argparse.ArgumentParser:
    """Register ``analyze`` on an argparse subparsers object; sets ``func``."""
    p = subparsers.add_parser(
        "analyze",
        help="equilibrium spin r*, admissible intervals, controllability, paper vs ours",
        description=__doc__.splitlines()[0],
    )
    p.add_argument("--stuck-prop", default=str(DEFAULT_PROP), metavar="N",
                   help="stuck propeller 1..4 (default 1)")
    p.add_argument("--stuck-angle", default=str(DEFAULT_STUCK_ANGLE_RAD), metavar="RAD",
                   help="stuck pitch c [rad] (default 0.18)")
    p.add_argument("--omega0", default=str(DEFAULT_OMEGA0_RAD_S), metavar="RAD_S|auto",
                   help="motor speed [rad/s] (default 707.7); 'auto' = the admissible speed "
                        "with the smallest |r*| (eq. (20) when reachable)")
    p.add_argument("--vehicle", metavar="TOML", help="vehicle override file ([vehicle] table)")
    p.add_argument("--plot", metavar="PNG", help="write Fig. 3 (r* and u4* against ω0)")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(func=run)
    return p


def _parse_prop(text) -> int:
    try:
        value = int(str(text).strip())
    except ValueError:
        raise ValueError(f"stuck propeller must be 1, 2, 3 or 4, got {text!r}") from None
    if not 1 <= value <= 4:
        raise ValueError(f"stuck propeller must be 1, 2, 3 or 4, got {value}")
    return value


def _parse_float(text, what: str) -> float:
    try:
        return float(str(text).strip())
    except ValueError:
        raise ValueError(f"{what} must be a number, got {text!r}") from None


def _none_if_nan(x: float) -> float | None:
    return None if not math.isfinite(x) else x


def compute(vehicle: VehicleParams, prop: int, c_rad: float, omega0_rad_s: float) -> dict:
    """Everything ``analyze`` reports, as a JSON-ready dict (raises ValueError on bad input)."""
    eq = analysis.equilibrium(vehicle, prop, c_rad, omega0_rad_s)
    lo, hi = analysis.omega0_interval_rad_s(vehicle, eq.c_rad)
    out = {
        "stuck_prop": eq.prop,
        "stuck_angle_rad": eq.c_rad,
        "omega0_rad_s": eq.omega0_rad_s,
        "r_star_rad_s": eq.r_star_rad_s,
        "u4_star_nm": eq.u4_star_nm,
        "alpha_star_rad": list(eq.alpha_star_rad),
        "c_min_rad": analysis.c_min_rad(vehicle),
        "c_max_rad": vehicle.pitch_limit_rad,
        "c_dagger_rad": analysis.c_dagger_rad(vehicle),
        "omega0_min_rad_s": lo,
        "omega0_max_rad_s": hi,
        "omega0_zero_spin_rad_s": _none_if_nan(analysis.omega0_zero_spin_rad_s(vehicle,
                                                                               eq.c_rad)),
        "zero_spin_achievable": analysis.zero_spin_achievable(vehicle, eq.c_rad),
        "omega0_min_abs_spin_rad_s": analysis.omega0_min_abs_spin_rad_s(vehicle, eq.c_rad),
    }
    out.update(analysis.linear_report(vehicle, eq))
    comparison = analysis.paper_comparison(vehicle)
    out.update({k: v for k, v in comparison.items() if k != "c_dagger_rad"})
    return out


def format_table(res: dict) -> str:
    """The readable default output."""
    deg = math.degrees
    a = res["alpha_star_rad"]
    r_lo, r_hi = res["r_star_range_rad_s"]
    u_lo, u_hi = res["u4_star_range_nm"]
    w0z = res["omega0_zero_spin_rad_s"]
    lines = [
        f"stuck propeller {res['stuck_prop']} at c = {res['stuck_angle_rad']:.4f} rad "
        f"({deg(res['stuck_angle_rad']):.2f} deg), omega0 = {res['omega0_rad_s']:.1f} rad/s",
        "",
        "equilibrium (eqs (10)-(14))",
        f"  alpha*                 {', '.join(f'{x:.4f}' for x in a)} rad (props 1-4)",
        f"  u4*                    {res['u4_star_nm']:+.5f} N m",
        f"  r*                     {res['r_star_rad_s']:+.4f} rad/s "
        f"({deg(res['r_star_rad_s']):+.2f} deg/s)",
        "admissible ranges (eqs (16), (17), (20), (22))",
        f"  c                      [{res['c_min_rad']:.4f}, {res['c_max_rad']:.4f}] rad",
        f"  omega0 for this c      [{res['omega0_min_rad_s']:.1f}, "
        f"{res['omega0_max_rad_s']:.1f}] rad/s",
        "  zero-spin omega0*      "
        + (f"{w0z:.1f} rad/s" if w0z is not None else "none (c <= 0)")
        + (" (reachable)" if res["zero_spin_achievable"] else " (not reachable)"),
        f"  omega0 of least |r*|   {res['omega0_min_abs_spin_rad_s']:.1f} rad/s",
        f"  c_dagger               {res['c_dagger_rad']:.4f} rad ({res['c_dagger_deg']:.2f} deg)",
        "controllability (eqs (23)-(26))",
        f"  rank, closed forms     {res['controllability_rank']} of 12, uncontrollable: "
        f"{', '.join(res['uncontrollable_states'])}",
        f"  rank, plant Jacobian   {res['controllability_rank_plant_jacobian']} of 12 "
        f"(r*-terms up to {res['max_rstar_term']:.3g}; r-mode eigenvalue "
        f"{res['yaw_rate_mode_eigenvalue_1_s']:.4f} 1/s, PBH margin "
        f"{res['yaw_rate_mode_pbh_margin']:.2g})",
        "",
        "paper vs ours",
        f"  {'':22} {'paper':>10} {'ours':>22}",
        f"  {'c_dagger [rad]':22} {res['paper_c_dagger_rad']:>10.3f} "
        f"{res['c_dagger_rad']:>22.4f}",
        f"  {'Fig. 3 r* range':22} {'+-' + format(res['paper_r_star_range_rad_s'], '.2f'):>10} "
        f"{f'[{r_lo:+.3f}, {r_hi:+.3f}] rad/s':>22}",
        f"  {'Fig. 3 u4* range':22} {'':>10} "
        f"{f'[{u_lo:+.3f}, {u_hi:+.3f}] N m':>22}",
        "",
        textwrap.fill(res["explanation"], width=96, initial_indent="  ",
                      subsequent_indent="  "),
    ]
    return "\n".join(lines)


def plot_fig3(vehicle: VehicleParams, path: str, prop: int = 1,
              mark: tuple[float, float] | None = None) -> None:
    """Fig. 3 from our numbers: r* (top) and u4* (bottom) against ω0 for several c."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    c_lo = analysis.c_min_rad(vehicle)
    c_hi = vehicle.pitch_limit_rad
    c_dag = analysis.c_dagger_rad(vehicle)
    cs = [math.radians(d) for d in FIG3_ANGLES_DEG if c_lo < math.radians(d) < c_hi] + [c_hi]
    fig, (ax_r, ax_u) = plt.subplots(2, 1, figsize=(7.5, 8.6), sharex=True)
    for c in cs:
        lo, hi = analysis.omega0_interval_rad_s(vehicle, c)
        w = np.linspace(lo, hi, 300)
        r = analysis.r_star_rad_s(vehicle, prop, c, w)
        u4 = analysis.u4_star_nm(vehicle, prop, c, w)
        style = ":" if c >= c_dag else "-"
        label = f"c = {c:.3f} rad ({math.degrees(c):.1f}°)"
        (line,) = ax_r.plot(w, r, style, label=label)
        ax_u.plot(w, u4, style, color=line.get_color(), label=label)
    for ax in (ax_r, ax_u):
        ax.axhline(0.0, color="k", lw=0.5)
        ax.grid(True, alpha=0.3)
    bound = analysis.PAPER_R_STAR_BOUND_RAD_S
    for ax in (ax_r, ax_u):
        ax.axhline(bound, color="grey", ls="--", lw=0.8)
        ax.axhline(-bound, color="grey", ls="--", lw=0.8)
    ax_r.text(0.01, 0.02, "dashed: the paper's ±0.13 bound", transform=ax_r.transAxes,
              fontsize=8)
    if mark is not None:
        ax_r.plot([mark[0]], [mark[1]], "ko", label="this run")
    ax_r.set_ylabel("r* [rad/s] (eq. (14) with l)")
    ax_u.set_ylabel("u4* [N·m] (eq. (13))")
    ax_u.set_xlabel("ω0 [rad/s]")
    ax_r.set_title(f"Fig. 3 from Table 1, propeller {prop} stuck "
                   f"(dotted: c ≥ c† = {c_dag:.4f} rad, zero spin reachable)", fontsize=10)
    handles, labels = ax_r.get_legend_handles_labels()
    fig.legend(handles, labels, loc="lower center", ncol=4, fontsize=7)
    fig.tight_layout(rect=(0.0, 0.07, 1.0, 1.0))
    fig.savefig(path, dpi=120)
    plt.close(fig)


def run(args: argparse.Namespace) -> int:
    """Entry point of ``analyze`` (Namespace -> exit code). Bad input: one stderr line, 2."""
    try:
        vehicle = load_toml(args.vehicle) if getattr(args, "vehicle", None) else VehicleParams()
        prop = _parse_prop(args.stuck_prop)
        c = _parse_float(args.stuck_angle, "stuck angle")
        omega_text = str(args.omega0).strip().lower()
        if omega_text == "auto":
            omega0 = analysis.omega0_min_abs_spin_rad_s(vehicle, c)
        else:
            omega0 = _parse_float(args.omega0, "omega0")
        res = compute(vehicle, prop, c, omega0)
        if args.plot:
            plot_fig3(vehicle, args.plot, prop, (res["omega0_rad_s"], res["r_star_rad_s"]))
    except (ValueError, OSError) as exc:
        print(f"cvpp-sitl analyze: error: {exc}", file=sys.stderr)
        return 2
    if args.json:
        print(json.dumps(res, allow_nan=False))
    else:
        print(format_table(res))
        if args.plot:
            print(f"\nFig. 3 written to {args.plot}")
    return 0
