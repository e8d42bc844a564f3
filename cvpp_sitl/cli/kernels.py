"""``cvpp-sitl kernels``: which compiled kernels serve, and building them ahead of time now.

``run`` starts the build in the background and ``bench`` before it measures
(cvpp_sitl/apps/kernels.py says when and how); this command says which serves and builds on
request. ``--child`` is the build's own process: it flies the warm-up here, through the same
parser and ``build_runtime`` as ``run``, so that numba compiles each kernel for exactly the
argument types ``run`` passes.
"""

from __future__ import annotations

import sys
import tempfile
from pathlib import Path

#: simulated seconds of each warm-up flight
WARMUP_S = 7.0
#: the warm-up's worlds: the default avionics and EKF in calm air, in wind with gusts and
#: turbulence (the physics step by step), the paper's noisy full-state sensors, and a jammed
#: servo at 4 s (the detector's isolation and the fault law)
WORLDS = {
    "calm": [],
    "wind": ["--param", "SIM_WIND_SPD=2", "--param", "SIM_GUST_STD=0.5", "--turbulence", "light"],
    "paper": ["--sensors", "state", "--noise"],
    "jam": [],
}


def add_parser(subparsers) -> None:
    p = subparsers.add_parser(
        "kernels", help="say which compiled kernels serve; build them ahead of time now",
        description="Say whether the kernels built ahead of time serve (no numba at run time) "
                    "or numba's JIT; --build builds them now (run starts that in the "
                    "background, bench before it measures).")
    p.add_argument("--build", action="store_true", help="build now unless a build matches")
    p.add_argument("--child", action="store_true", help=argparse_hidden())
    p.add_argument("--background", action="store_true", help=argparse_hidden())
    p.set_defaults(func=run)


def argparse_hidden() -> str:
    import argparse

    return argparse.SUPPRESS


def run(args) -> int:
    from cvpp_sitl.apps import kernels

    if args.child:
        return kernels.build_here(warm_up, background=args.background)
    if args.build:
        return 0 if kernels.ensure_built() is not None else 1
    where = kernels.built()
    why = kernels.failure()
    print(f"kernels: built ahead of time ({where})" if where else
          f"kernels: numba's JIT (the ahead-of-time build failed: {why})" if why else
          "kernels: numba's JIT (no build for these sources yet; `cvpp-sitl kernels --build`)")
    return 0


def warm_up() -> None:
    """Seeded ``run`` flights in each of :data:`WORLDS` (a take-off and a 3 m leg), logged as
    ``run`` logs (the log's rows come from kernels too)."""
    from cvpp_sitl.autopilot.mission import Mission, MissionItem, save_plan
    from cvpp_sitl.autopilot.vocabulary import MavNumbers as mav
    from cvpp_sitl.model.frames import PX4_DEFAULT_HOME, enu_to_geodetic
    from cvpp_sitl.model.params import FaultSpec

    from . import build_parser
    from .run import build_runtime

    with tempfile.TemporaryDirectory() as d:
        mission = Path(d) / "hop.plan"
        home = PX4_DEFAULT_HOME
        lat, lon, _ = enu_to_geodetic(home, (0.0, 3.0, 0.0))
        rel = mav.MAV_FRAME_GLOBAL_RELATIVE_ALT
        save_plan(Mission((
            MissionItem(seq=1, frame=rel, command=mav.MAV_CMD_NAV_TAKEOFF, x=home.lat_deg,
                        y=home.lon_deg, z=2.0),
            MissionItem(seq=2, frame=rel, command=mav.MAV_CMD_NAV_WAYPOINT, x=float(lat),
                        y=float(lon), z=2.0),
        ), home=home), mission)
        for world, extra in WORLDS.items():
            args = build_parser(only="run").parse_args([
                "run", "--seed", "7", "--mission", str(mission), "--auto-start-s", "0.5",
                "--duration-s", repr(WARMUP_S), "--param", "FS_GCS_ENABLE=0", *extra,
                "--speedup", "0", "--link", "udpin:127.0.0.1:0", "--log", f"{d}/{world}.mcap",
                "--quiet",
                "--params", "none"])  # fmt: skip
            rt = build_runtime(args)
            if world == "jam":
                rt.step_hooks.append(_jam_at(4_000_000, FaultSpec(2, 0.08)))
            rt.run(install_signals=False)
            print(f"kernels: warm-up flight '{world}' done", file=sys.stderr, flush=True)


def _jam_at(t_us: int, fault):
    done: list = []

    def hook(rt) -> None:
        if not done and rt.vehicle.now_us >= t_us:
            done.append(rt.vehicle.set_fault(fault, "kernel build"))

    return hook
