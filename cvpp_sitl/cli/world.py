"""Command-line options of the simulated world shared by ``run``, ``fly`` and ``montecarlo``.

Wind (mean, Dryden turbulence, discrete gusts; ``docs/sensors.md`` and ``model/disturbance.py``)
and model mismatch (the plant's parameters perturbed while the onboard side keeps the nominal
ones). Parsing only: the values go into :class:`~cvpp_sitl.model.params.WindParams` and
:func:`~cvpp_sitl.model.params.perturbed`.
"""

from __future__ import annotations

import argparse
import math

from . import UsageError


def _floats(text: str, n_min: int, n_max: int, what: str) -> list[float]:
    try:
        values = [float(v) for v in text.split(",")]
    except ValueError:
        raise argparse.ArgumentTypeError(f"{what}: expected numbers, got {text!r}") from None
    if not n_min <= len(values) <= n_max or not all(math.isfinite(v) for v in values):
        raise argparse.ArgumentTypeError(f"{what}: expected {n_min}..{n_max} finite numbers "
                                         f"separated by commas, got {text!r}")
    return values


def wind_arg(text: str) -> tuple[float, float]:
    """``--wind SPEED[,FROM_DEG]``: mean wind [m/s] and the direction it blows from [deg]."""
    v = _floats(text, 1, 2, "--wind")
    if v[0] < 0:
        raise argparse.ArgumentTypeError(f"--wind: speed must be >= 0, got {v[0]:g}")
    return v[0], (v[1] if len(v) > 1 else 0.0)


def turbulence_arg(text: str) -> float:
    """``--turbulence light|moderate|severe|W20``: the Dryden intensity as W20 [m/s]."""
    from cvpp_sitl.model.params import TURBULENCE_W20_M_S

    key = text.strip().lower()
    if key in TURBULENCE_W20_M_S:
        return TURBULENCE_W20_M_S[key]
    try:
        value = float(key)
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"--turbulence: expected light, moderate, severe or W20 in m/s, got {text!r}"
        ) from None
    if not (math.isfinite(value) and value >= 0):
        raise argparse.ArgumentTypeError(f"--turbulence: W20 must be >= 0 m/s, got {text!r}")
    return value


def gust_arg(text: str) -> list[float]:
    """``--gust PEAK[,DURATION_S[,START_S[,PERIOD_S]]]``: 1-cosine gusts along the wind."""
    return _floats(text, 1, 4, "--gust")


def add_wind_options(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("wind (docs/sensors.md)")
    g.add_argument("--wind", type=wind_arg, metavar="SPEED[,FROM_DEG]",
                   help="mean wind [m/s] blowing from FROM_DEG (clockwise from North, "
                        "ArduPilot's SIM_WIND_DIR; default 0 = from the North)")
    g.add_argument("--turbulence", type=turbulence_arg, metavar="LEVEL|W20",
                   help="Dryden turbulence, MIL-F-8785C: light, moderate, severe, or the wind "
                        "speed at 20 ft W20 [m/s] that sets its intensity")
    g.add_argument("--gust", type=gust_arg, metavar="PEAK[,DUR_S[,START_S[,PERIOD_S]]]",
                   help="1-cosine gusts along the mean wind: peak [m/s], duration (2 s), first "
                        "at (10 s), repeating every (0 = once)")


def wind_params(args, base=None):
    """The WindParams the wind options describe (``base`` for what they leave out)."""
    from cvpp_sitl.model.params import WindParams, replace

    w = base or WindParams()
    changes = {}
    if getattr(args, "wind", None) is not None:
        speed, from_deg = args.wind
        r = math.radians(from_deg)
        changes.update(mean_east_m_s=-speed * math.sin(r), mean_north_m_s=-speed * math.cos(r))
    if getattr(args, "turbulence", None) is not None:
        changes["turbulence_w20_m_s"] = args.turbulence
    if getattr(args, "gust", None) is not None:
        names = ("discrete_gust_m_s", "discrete_gust_s", "discrete_gust_start_s",
                 "discrete_gust_period_s")
        changes.update(dict(zip(names, args.gust, strict=False)))
    try:
        return replace(w, **changes) if changes else w
    except ValueError as err:
        raise UsageError(f"wind: {err}") from None


MISMATCH_NAMES = ("mass", "inertia_x", "inertia_y", "inertia_z", "inertia", "k1", "k2", "k3",
                  "k4", "servo_cutoff")


def mismatch_arg(text: str) -> tuple[str, float]:
    """``--mismatch NAME=FACTOR``: one plant parameter as a factor of the nominal one."""
    name, sep, value = text.partition("=")
    name = name.strip().lower()
    if not sep or name not in MISMATCH_NAMES:
        raise argparse.ArgumentTypeError(
            f"--mismatch expects NAME=FACTOR with NAME one of {', '.join(MISMATCH_NAMES)}, "
            f"got {text!r}")
    try:
        factor = float(value)
    except ValueError:
        raise argparse.ArgumentTypeError(f"--mismatch {name}: {value!r} is not a number") from None
    if not (math.isfinite(factor) and factor > 0):
        raise argparse.ArgumentTypeError(f"--mismatch {name}: factor must be > 0, got {value}")
    return name, factor


def add_mismatch_option(p: argparse.ArgumentParser) -> None:
    p.add_argument("--mismatch", type=mismatch_arg, action="append", default=[],
                   metavar="NAME=FACTOR",
                   help="perturb the simulated vehicle only (the onboard estimator and "
                        "controller keep the nominal model): " + ", ".join(MISMATCH_NAMES)
                        + " (inertia = all three axes), e.g. --mismatch mass=1.1 (repeatable)")


def mismatch_params(args):
    from cvpp_sitl.model.params import ModelMismatch

    factors: dict[str, float] = {}
    for name, factor in getattr(args, "mismatch", None) or []:
        if name == "inertia":
            for axis in "xyz":
                factors[f"inertia_{axis}"] = factor
        else:
            factors[name] = factor
    return ModelMismatch(**factors)
