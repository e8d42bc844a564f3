"""A campaign spec: scenario, factors (fixed, grid or drawn per trial), trials, seed, metrics.

A spec is a TOML (or YAML) file; :func:`load_spec` reads it, :func:`parse_spec` validates a
mapping. Every key is checked: an unknown key, a factor that does not apply to the scenario, or
a factor whose model is not in this build is an error naming it, never silently ignored.

Layout of the trials. The grid factors (a list of values, or ``{linspace = [a, b, n]}``) span
*cells*, the cartesian product of their values in the order of :data:`FACTORS`; every cell holds
the same number of trials (``trials_per_cell``, or ``trials`` / number of cells). Trial ``i`` is
replicate ``i % trials_per_cell`` of cell ``i // trials_per_cell``. Drawn factors
(``{uniform = [a, b]}``, ``{normal = [mean, std]}``, ``{choice = [...]}``) are drawn per trial from
that trial's own random stream (:func:`trial_rng`), so a trial's inputs and result depend only on
the spec and its index: not on chunking, worker count or machine.

In the hover scenario, the trials of one batch chunk share the vehicle, the fault, ω0 and the
noise figures (the batch controller and estimator hold them once for all N vehicles) and the
turbulence intensity (one W20 for the Dryden kernel): those *group* factors must be fixed or
grids there; per-trial factors (initial state, wind, gusts, the plant's parameter mismatch: the
batch plant has a parameter row per vehicle) may be drawn. In the flight scenarios every trial
is its own vehicle and any factor may be drawn.
"""

from __future__ import annotations

import hashlib
import json
import math
import tomllib
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any

import numpy as np

from cvpp_sitl.model.params import TURBULENCE_W20_M_S, VehicleParams

SCENARIOS = ("hover", "square", "mission")
FLIGHT_SCENARIOS = ("square", "mission")


@dataclass(frozen=True)
class Factor:
    """One input of a trial: its name (with unit), default, where it applies, what it needs."""

    name: str
    default: Any
    help: str
    group: bool = False  # shared by a hover batch chunk (must be fixed or a grid there)
    scenarios: tuple[str, ...] = SCENARIOS
    kind: str = "float"  # "float", "int", "omega0" (rad/s or "auto"), "str"
    needs: str | None = None  # the missing model: refused with this text while it is missing
    choices: tuple | None = None


#: Every factor a spec may set, in the canonical order of the cells and of the Parquet columns.
FACTORS: tuple[Factor, ...] = (
    Factor("prop", 1, "stuck propeller 1..4", group=True, kind="int", choices=(1, 2, 3, 4)),
    Factor("c_rad", 0.05, "stuck pitch angle c [rad], within ±α_sat", group=True),
    Factor("omega0", 996.9, "central motor speed [rad/s] or 'auto' (toward zero spin)",
           group=True, kind="omega0"),
    Factor("snr_db", math.inf, "the paper's full-state noise as SNR [dB] (20 = the paper's); "
           "inf = none", group=True),
    Factor("servo_cutoff_hz", 10.0, "pitch-servo lag cut-off [Hz] (plant and onboard model)",
           group=True),
    Factor("roll0_rad", 0.0, "initial roll φ0 [rad]", scenarios=("hover",)),
    Factor("pitch0_rad", 0.0, "initial pitch θ0 [rad]", scenarios=("hover",)),
    Factor("yaw0_rad", 0.0, "initial yaw ψ0 [rad]", scenarios=("hover",)),
    Factor("p0_rad_s", 0.0, "initial body roll rate [rad/s]", scenarios=("hover",)),
    Factor("q0_rad_s", 0.0, "initial body pitch rate [rad/s]", scenarios=("hover",)),
    Factor("r0_rad_s", 0.0, "initial body yaw rate [rad/s]", scenarios=("hover",)),
    Factor("vel0_east_m_s", 0.0, "initial velocity, world x East [m/s]", scenarios=("hover",)),
    Factor("vel0_north_m_s", 0.0, "initial velocity, world y North [m/s]", scenarios=("hover",)),
    Factor("vel0_up_m_s", 0.0, "initial velocity, world z Up [m/s]", scenarios=("hover",)),
    Factor("wind_east_m_s", 0.0, "mean wind toward world x East [m/s]"),
    Factor("wind_north_m_s", 0.0, "mean wind toward world y North [m/s]"),
    Factor("wind_up_m_s", 0.0, "mean wind toward world z Up [m/s]"),
    Factor("gust_std_m_s", 0.0, "gust standard deviation per axis [m/s] (Gauss-Markov)"),
    Factor("gust_time_constant_s", 2.0, "gust correlation time [s]"),
    # -- the world of issue 10: Dryden turbulence, 1-cosine gusts, sensor suite, mismatch ---------
    Factor("turbulence_w20_m_s", 0.0, "Dryden turbulence (MIL-F-8785C low altitude) intensity as "
           "W20, the wind at 20 ft [m/s]: a number, or none | light | moderate | severe",
           group=True, kind="w20"),
    Factor("gust_peak_m_s", 0.0, "1-cosine gust along the mean wind (east without one): peak "
           "[m/s]; 0 = none"),
    Factor("gust_start_s", 1.0, "1-cosine gust: start [s]"),
    Factor("gust_duration_s", 1.0, "1-cosine gust: duration [s]"),
    Factor("sensors", "state", "sensor model: state (the paper's full-state noise, snr_db) | "
           "avionics (IMU, GPS, baro, mag and the EKF; 'fc' is the same; flights only)",
           group=True, kind="str", choices=("state", "avionics")),
    Factor("mismatch_mass_frac", 0.0, "plant mass / nominal − 1 (the onboard model keeps the "
           "nominal vehicle)"),
    Factor("mismatch_inertia_frac", 0.0, "plant Ix, Iy, Iz / nominal − 1"),
    Factor("mismatch_k1_frac", 0.0, "plant k1 (thrust) / nominal − 1"),
    Factor("mismatch_k2_frac", 0.0, "plant k2 (torque) / nominal − 1"),
    Factor("mismatch_k3_frac", 0.0, "plant k3 (torque) / nominal − 1"),
    Factor("mismatch_k4_frac", 0.0, "plant k4 (torque) / nominal − 1"),
    # -- the faults of issue 9: kinds, onset, the onboard detector ---------------------------
    Factor("fault_kind", "jam-at", "jam-at (slews at d_α to c and stays: the paper's stuck "
           "pitch; 'stuck' is the same) | jam (freezes where it is) | runaway (drives to c) | "
           "intermittent (freezes, frees, freezes again, 1 s mean each)", group=True,
           kind="str", choices=("jam-at", "jam", "runaway", "intermittent")),
    Factor("fault_onset_s", 0.0, "time the fault appears [s] (0 = from power-up, the servo "
           "already there)"),
    Factor("fault_knowledge", "oracle", "oracle (the paper: the law is told the fault at once) "
           "| detect (the onboard fault detector of control/fdi.py finds it)", group=True,
           kind="str", choices=("oracle", "detect")),
)
#: The mismatch factors and the ModelMismatch fields each scales (factor = 1 + value).
MISMATCH_FIELDS = {
    "mismatch_mass_frac": ("mass",),
    "mismatch_inertia_frac": ("inertia_x", "inertia_y", "inertia_z"),
    "mismatch_k1_frac": ("k1",), "mismatch_k2_frac": ("k2",), "mismatch_k3_frac": ("k3",),
    "mismatch_k4_frac": ("k4",),
}
SENSOR_ALIASES = {"fc": "avionics"}
FAULT_KIND_ALIASES = {"stuck": "jam-at"}
FACTOR_BY_NAME = {f.name: f for f in FACTORS}

#: Metrics per scenario, in column order. ``needs`` as for factors.
METRICS: dict[str, str] = {
    "survived": "recovered at settle_s and still within the bounds at the end, not crashed",
    "recovered": "within the criterion's bounds at settle_s (the paper's success)",
    "crashed": "hit the ground too hard (plant's crash) or the state diverged",
    "max_deviation_m": "largest distance to the target (hover) or the planned path (flights)",
    "settle_time_s": "time after which the criterion holds to the end (nan: never)",
    "mean_r_rad_s": "mean true yaw rate r over the last r_window_s (hover) / the hover hold",
    "spin_balance_r_rad_s": "the yaw rate at which the yaw moment measured over the r window "
                            "(Iz ṙ + kγ r|r|) balances the drag, as eq. (12) (hover)",
    "r_star_rad_s": "theory's self-spin rate r* of eq. (14) at the cell's c and ω0 (nan outside "
                    "the admissible interval of eq. (16))",
    "final_omega0_rad_s": "the central motor's speed at the end",
    "final_tilt_rad": "tilt of body z from vertical at the end",
    "final_rate_rad_s": "max(|p|, |q|) at the end",
    "final_distance_m": "distance to the target (hover) or the landing error (flights) at the end",
    "mission_complete": "the mission finished (flights)",
    "tracking_rmse_m": "RMS distance to the planned path on the legs (flights)",
    "detection_delay_s": "the detector's first departure from healthy at or after the onset, "
                         "minus the onset [s] (nan: oracle, or never detected)",
    "isolation_delay_s": "its first isolation after the onset, minus the onset [s]",
    "isolated_prop": "the propeller the detector holds stuck at the end (0: none)",
    "angle_error_rad": "its estimated angle minus the true one at the end (nan: none)",
    "false_alarms": "departures from healthy before the onset",
}
#: The detector's metrics (nan / 0 when fault_knowledge is oracle).
FDI_METRICS = ("detection_delay_s", "isolation_delay_s", "isolated_prop", "angle_error_rad",
               "false_alarms")
SCENARIO_METRICS = {
    "hover": ("survived", "recovered", "crashed", "max_deviation_m", "settle_time_s",
              "mean_r_rad_s", "spin_balance_r_rad_s", "r_star_rad_s", "final_omega0_rad_s",
              "final_tilt_rad", "final_rate_rad_s", "final_distance_m", *FDI_METRICS),
    "square": ("survived", "crashed", "mission_complete", "max_deviation_m", "tracking_rmse_m",
               "mean_r_rad_s", "r_star_rad_s", "final_omega0_rad_s", "final_distance_m",
               *FDI_METRICS),
}
SCENARIO_METRICS["mission"] = SCENARIO_METRICS["square"]
METRIC_NEEDS: dict[str, str] = {}  # metrics whose model is not in this build


class SpecError(ValueError):
    """A spec that cannot run: one sentence naming the key, the value and what is allowed."""


# --- values of one factor --------------------------------------------------------------------

@dataclass(frozen=True)
class Fixed:
    value: Any


@dataclass(frozen=True)
class Grid:
    values: tuple


@dataclass(frozen=True)
class Draw:
    """Drawn per trial: ``dist`` is "uniform" (lo, hi), "normal" (mean, std) or "choice"."""

    dist: str
    args: tuple


def _check_value(f: Factor, v: Any, where: str) -> Any:
    if f.kind == "omega0":
        if isinstance(v, str):
            if v.strip().lower() != "auto":
                raise SpecError(f"{where}: omega0 must be a speed in rad/s or 'auto', got {v!r}")
            return "auto"
        v = _number(v, where)
        if not v > 0.0:
            raise SpecError(f"{where}: omega0 must be > 0 rad/s, got {v!r}")
        return v
    if f.kind == "w20":
        if isinstance(v, str):
            key = v.strip().lower()
            if key == "none":
                return 0.0
            if key not in TURBULENCE_W20_M_S:
                raise SpecError(f"{where}: {f.name} must be W20 in m/s or one of none, "
                                f"{', '.join(TURBULENCE_W20_M_S)}; got {v!r}")
            return TURBULENCE_W20_M_S[key]
        v = _number(v, where)
        if v < 0.0:
            raise SpecError(f"{where}: {f.name} must be >= 0 m/s, got {v!r}")
        return v
    if f.name == "sensors" and isinstance(v, str):
        v = SENSOR_ALIASES.get(v.strip().lower(), v)
    if f.name == "fault_kind" and isinstance(v, str):
        v = FAULT_KIND_ALIASES.get(v.strip().lower(), v)
    if f.kind == "int":
        if isinstance(v, bool) or not isinstance(v, int):
            raise SpecError(f"{where}: {f.name} must be an integer, got {v!r}")
    elif f.kind == "str":
        if not isinstance(v, str):
            raise SpecError(f"{where}: {f.name} must be a string, got {v!r}")
    else:
        v = _number(v, where, allow_inf=f.name == "snr_db")
    if f.choices is not None and v not in f.choices and f.needs is None:
        raise SpecError(f"{where}: {f.name} must be one of {list(f.choices)}, got {v!r}")
    return v


def _number(v: Any, where: str, allow_inf: bool = False) -> float:
    if isinstance(v, str) and allow_inf and v.strip().lower() in ("inf", "none", "off"):
        return math.inf
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise SpecError(f"{where}: expected a number, got {v!r}")
    v = float(v)
    if math.isnan(v) or (math.isinf(v) and not allow_inf):
        raise SpecError(f"{where}: expected a finite number, got {v!r}")
    return v


def parse_factor(f: Factor, raw: Any) -> Fixed | Grid | Draw:
    """A factor's value in the spec: scalar, list (grid), linspace (grid) or a distribution."""
    where = f"factors.{f.name}"
    if isinstance(raw, list):
        if not raw:
            raise SpecError(f"{where}: an empty list of values")
        vals = tuple(_check_value(f, v, f"{where}[{i}]") for i, v in enumerate(raw))
        if len(set(vals)) != len(vals):
            raise SpecError(f"{where}: repeated values in {list(raw)}")
        return Grid(vals)
    if isinstance(raw, dict):
        if len(raw) != 1:
            raise SpecError(f"{where}: give exactly one of linspace, uniform, normal, choice; "
                            f"got {sorted(raw)}")
        (key, args), = raw.items()
        if key == "choice":
            if not isinstance(args, list) or not args:
                raise SpecError(f"{where}.choice: expected a non-empty list of values")
            return Draw("choice", tuple(_check_value(f, v, f"{where}.choice") for v in args))
        if f.kind not in ("float", "omega0", "w20"):
            raise SpecError(f"{where}: {key} needs a numeric factor; {f.name} takes a value, a "
                            f"list or {{choice = [...]}}")
        if not isinstance(args, list):
            raise SpecError(f"{where}.{key}: expected a list, got {args!r}")
        nums = tuple(_number(a, f"{where}.{key}") for a in args)
        if key == "linspace":
            if len(nums) != 3 or nums[2] != int(nums[2]) or nums[2] < 1:
                raise SpecError(f"{where}.linspace: expected [start, stop, count >= 1], got {args}")
            vals = tuple(float(v) for v in np.linspace(nums[0], nums[1], int(nums[2])))
            return Grid(tuple(_check_value(f, v, where) for v in vals))
        if key == "uniform":
            if len(nums) != 2 or not nums[0] <= nums[1]:
                raise SpecError(f"{where}.uniform: expected [low, high] with low <= high, "
                                f"got {args}")
            for v in nums:
                _check_value(f, v, where)
            return Draw("uniform", nums)
        if key == "normal":
            if len(nums) != 2 or nums[1] < 0.0:
                raise SpecError(f"{where}.normal: expected [mean, std >= 0], got {args}")
            return Draw("normal", nums)
        raise SpecError(f"{where}: unknown form {key!r}; use a value, a list, or one of "
                        "linspace, uniform, normal, choice")
    return Fixed(_check_value(f, raw, where))


# --- scenario settings -----------------------------------------------------------------------

@dataclass(frozen=True)
class Criterion:
    """Hover recovery succeeds when, at ``settle_s``, every figure is within its bound."""

    settle_s: float = 5.0  # [s]
    tilt_rad: float = 0.05  # angle between body z and world z [rad]
    rate_rad_s: float = 0.1  # |p| and |q| [rad/s]
    position_m: float = 0.5  # distance to the target [m]

    def text(self) -> str:
        return (f"at t = {self.settle_s:g} s: tilt < {self.tilt_rad:g} rad, |p|, |q| < "
                f"{self.rate_rad_s:g} rad/s, distance to target < {self.position_m:g} m")


@dataclass(frozen=True)
class HoverSettings:
    """The hover-recovery trial: length, where the yaw rate is averaged, rates, ground."""

    duration_s: float = 5.0  # trial length [s] (>= criterion.settle_s)
    r_window_s: float = 1.0  # mean r over the last this long [s]
    altitude_m: float = math.inf  # start height above the ground [m]; inf = free air (paper)
    control_hz: int = 250
    metrics_hz: int = 50  # deviation and settling sampled at this rate


@dataclass(frozen=True)
class FlightSettings:
    """The flight trial: the mission, the hover hold for r, the time limit."""

    mission: str = ""  # path of a .plan or WPL file (scenario "mission"), relative to the spec
    hover_s: float = 30.0  # hover hold after take-off where r is measured [s]; 0 = none
    max_time_s: float = 600.0
    control_hz: int = 250


@dataclass(frozen=True)
class CampaignSpec:
    """A validated campaign (see the module docstring)."""

    name: str
    scenario: str
    seed: int
    trials_per_cell: int
    factors: dict[str, Fixed | Grid | Draw]  # every factor of the scenario (defaults filled in)
    metrics: tuple[str, ...]
    criterion: Criterion = Criterion()
    hover: HoverSettings = HoverSettings()
    flight: FlightSettings = FlightSettings()
    vehicle: dict = field(default_factory=dict)  # VehicleParams overrides
    chunk_trials: int = 50  # execution only: trials per task (does not change any result)
    mission_text: str = ""  # the mission file's content (flights), carried to the workers
    source: str = "<spec>"

    # -- layout ---------------------------------------------------------------------------------
    @property
    def grid_names(self) -> tuple[str, ...]:
        return tuple(n for n, v in self.factors.items() if isinstance(v, Grid))

    @property
    def n_cells(self) -> int:
        return int(np.prod([len(self.factors[n].values) for n in self.grid_names], dtype=np.int64))

    @property
    def trials(self) -> int:
        return self.n_cells * self.trials_per_cell

    def cell_values(self, cell: int) -> dict[str, Any]:
        """The grid factors' values of cell ``cell`` (last grid factor varies fastest)."""
        out = {}
        for name in reversed(self.grid_names):
            vals = self.factors[name].values
            cell, k = divmod(cell, len(vals))
            out[name] = vals[k]
        return {n: out[n] for n in self.grid_names}

    def vehicle_params(self) -> VehicleParams:
        return VehicleParams(**self.vehicle)

    # -- identity -------------------------------------------------------------------------------
    def to_dict(self) -> dict:
        """Everything that determines the rows, JSON-ready (execution options left out)."""
        def fv(v):
            if isinstance(v, Fixed):
                return {"fixed": _json_value(v.value)}
            if isinstance(v, Grid):
                return {"grid": [_json_value(x) for x in v.values]}
            return {v.dist: [_json_value(x) for x in v.args]}

        return {
            "name": self.name, "scenario": self.scenario, "seed": self.seed,
            "trials_per_cell": self.trials_per_cell, "trials": self.trials,
            "cells": self.n_cells,
            "factors": {n: fv(v) for n, v in self.factors.items()},
            "metrics": list(self.metrics),
            "criterion": _json_dict(self.criterion), "hover": _json_dict(self.hover),
            "flight": {**_json_dict(self.flight), "mission": self.flight.mission},
            "vehicle": dict(self.vehicle),
            "mission_sha256": hashlib.sha256(self.mission_text.encode()).hexdigest()
            if self.mission_text else None,
        }

    def digest(self) -> str:
        """sha256 of :meth:`to_dict` (the campaign's identity; a resume must match it)."""
        text = json.dumps(self.to_dict(), sort_keys=True, separators=(",", ":"))
        return hashlib.sha256(text.encode()).hexdigest()


def _json_value(v):
    if isinstance(v, float) and math.isinf(v):
        return "inf" if v > 0 else "-inf"
    return v


def _json_dict(obj) -> dict:
    return {f.name: _json_value(getattr(obj, f.name)) for f in fields(obj)}


def trial_rng(seed: int, trial: int, stream: int = 0) -> np.random.Generator:
    """Trial ``trial``'s own random stream ``stream`` (0: factor draws, 1: sensor noise,
    2: gusts, 3: the flight's vehicle seed, 4: Dryden turbulence): SeedSequence(seed) spawned
    by the index."""
    return np.random.default_rng(np.random.SeedSequence(seed, spawn_key=(trial, stream)))


def trial_inputs(spec: CampaignSpec, trial: int) -> dict[str, Any]:
    """Every factor's value for trial ``trial`` (grid from its cell, draws from its stream)."""
    if not 0 <= trial < spec.trials:
        raise ValueError(f"trial {trial} outside 0..{spec.trials - 1}")
    cell, rep = divmod(trial, spec.trials_per_cell)
    grid = spec.cell_values(cell)
    rng = trial_rng(spec.seed, trial)
    out: dict[str, Any] = {"trial": trial, "cell": cell, "rep": rep}
    for name, v in spec.factors.items():  # canonical order: the draws happen in this order
        if isinstance(v, Fixed):
            out[name] = v.value
        elif isinstance(v, Grid):
            out[name] = grid[name]
        elif v.dist == "uniform":
            out[name] = float(rng.uniform(v.args[0], v.args[1]))
        elif v.dist == "normal":
            out[name] = float(rng.normal(v.args[0], v.args[1]))
        else:
            out[name] = v.args[int(rng.integers(len(v.args)))]
    return out


# --- parsing ---------------------------------------------------------------------------------

_TOP = {"campaign", "factors", "criterion", "hover", "flight", "vehicle"}
_CAMPAIGN_KEYS = {"name", "scenario", "trials", "trials_per_cell", "seed", "metrics",
                  "chunk_trials"}


def load_spec(path: str | Path) -> CampaignSpec:
    """Read a TOML (``.toml``) or YAML (``.yaml``/``.yml``) spec file."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as exc:
        raise SpecError(f"{path}: cannot read the spec ({exc.strerror})") from None
    if path.suffix.lower() in (".yaml", ".yml"):
        import yaml

        try:
            data = yaml.safe_load(text)
        except yaml.YAMLError as exc:
            raise SpecError(f"{path}: not valid YAML ({str(exc).splitlines()[0]})") from None
    else:
        try:
            data = tomllib.loads(text)
        except tomllib.TOMLDecodeError as exc:
            raise SpecError(f"{path}: not valid TOML ({exc})") from None
    if not isinstance(data, dict):
        raise SpecError(f"{path}: expected tables {sorted(_TOP)}")
    return parse_spec(data, source=str(path), base_dir=path.parent)


def _settings(cls, table: Any, where: str):
    if table is None:
        return cls()
    if not isinstance(table, dict):
        raise SpecError(f"[{where}] must be a table")
    known = {f.name: f for f in fields(cls)}
    unknown = set(table) - set(known)
    if unknown:
        raise SpecError(f"[{where}]: unknown key(s) {sorted(unknown)}; known: {sorted(known)}")
    values = {}
    for k, v in table.items():
        default = known[k].default
        if isinstance(default, str):
            if not isinstance(v, str):
                raise SpecError(f"{where}.{k}: expected a string, got {v!r}")
        elif isinstance(default, int):
            if isinstance(v, bool) or not isinstance(v, int) or v <= 0:
                raise SpecError(f"{where}.{k}: expected a positive integer, got {v!r}")
        else:
            v = _number(v, f"{where}.{k}", allow_inf=(k == "altitude_m"))
            if not v > 0.0 and not (k == "hover_s" and v == 0.0):
                raise SpecError(f"{where}.{k}: must be > 0, got {v!r}")
        values[k] = v
    return cls(**values)


def parse_spec(data: dict, *, source: str = "<spec>", base_dir: Path | None = None,
               chunk_trials: int | None = None) -> CampaignSpec:
    """Validate a spec mapping (the parsed file); raises :class:`SpecError` naming the key."""
    unknown = set(data) - _TOP
    if unknown:
        raise SpecError(f"{source}: unknown table(s) {sorted(unknown)}; expected {sorted(_TOP)}")
    camp = data.get("campaign")
    if not isinstance(camp, dict):
        raise SpecError(f"{source}: a [campaign] table is required (scenario, trials, seed)")
    unknown = set(camp) - _CAMPAIGN_KEYS
    if unknown:
        raise SpecError(f"[campaign]: unknown key(s) {sorted(unknown)}; known: "
                        f"{sorted(_CAMPAIGN_KEYS)}")
    scenario = camp.get("scenario", "hover")
    if scenario not in SCENARIOS:
        raise SpecError(f"campaign.scenario must be one of {list(SCENARIOS)}, got {scenario!r}")
    seed = camp.get("seed", 0)
    if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
        raise SpecError(f"campaign.seed must be an integer >= 0, got {seed!r}")

    # factors
    table = data.get("factors") or {}
    if not isinstance(table, dict):
        raise SpecError("[factors] must be a table")
    factors: dict[str, Fixed | Grid | Draw] = {}
    for name in table:
        f = FACTOR_BY_NAME.get(name)
        if f is None:
            raise SpecError(f"factors.{name}: unknown factor; known: "
                            f"{[x.name for x in FACTORS]}")
        if scenario not in f.scenarios:
            raise SpecError(f"factors.{name}: does not apply to scenario {scenario!r} "
                            f"(only {list(f.scenarios)})")
    for f in FACTORS:
        if scenario not in f.scenarios:
            continue
        if f.name not in table:
            factors[f.name] = Fixed(f.default)
            continue
        value = parse_factor(f, table[f.name])
        if f.needs is not None and _differs_from_today(f, value):
            raise SpecError(f"factors.{f.name}: needs {f.needs}, which is not in this build yet")
        if scenario == "hover" and f.name == "sensors" and "avionics" in _values(value):
            raise SpecError(
                "factors.sensors: 'avionics' cannot fly the hover-recovery batch: its EKF "
                "calibrates its gyros and levels itself on the ground before take-off, and "
                "these trials start tumbling in free air; use 'state' (the paper's model, "
                "snr_db) for hover, 'avionics' in the square and mission scenarios")
        if scenario == "hover" and f.group and isinstance(value, Draw):
            raise SpecError(
                f"factors.{f.name}: in the hover scenario every trial of a batch chunk shares "
                f"{f.name}; give it as a value, a list or a linspace, not a distribution")
        factors[f.name] = value
    vehicle = data.get("vehicle") or {}
    if not isinstance(vehicle, dict):
        raise SpecError("[vehicle] must be a table of VehicleParams fields")
    names = {f.name for f in fields(VehicleParams)}
    unknown = set(vehicle) - names
    if unknown:
        raise SpecError(f"[vehicle]: unknown key(s) {sorted(unknown)}")
    try:
        vp = VehicleParams(**{k: _number(v, f"vehicle.{k}") for k, v in vehicle.items()})
    except ValueError as exc:
        raise SpecError(f"[vehicle]: {exc}") from None
    vehicle = {k: float(v) for k, v in vehicle.items()}
    _check_factor_ranges(factors, vp)

    # trials
    n_grid = int(np.prod([len(v.values) for v in factors.values() if isinstance(v, Grid)],
                         dtype=np.int64))
    per_cell = camp.get("trials_per_cell")
    total = camp.get("trials")
    if (per_cell is None) == (total is None):
        raise SpecError("[campaign]: give exactly one of trials (total) and trials_per_cell")
    for key, v in (("trials", total), ("trials_per_cell", per_cell)):
        if v is not None and (isinstance(v, bool) or not isinstance(v, int) or v < 1):
            raise SpecError(f"campaign.{key} must be a positive integer, got {v!r}")
    if per_cell is None:
        if total % n_grid:
            raise SpecError(f"campaign.trials = {total} is not a multiple of the {n_grid} grid "
                            f"cells; use {max(1, total // n_grid) * n_grid} or trials_per_cell")
        per_cell = total // n_grid
    if per_cell * n_grid > 10**9:
        raise SpecError(f"{per_cell * n_grid} trials: more than 10^9 in one campaign")

    # metrics
    available = SCENARIO_METRICS[scenario]
    metrics = camp.get("metrics", list(available))
    if not isinstance(metrics, list) or not metrics:
        raise SpecError("campaign.metrics must be a non-empty list of metric names")
    for m in metrics:
        if m in METRIC_NEEDS:
            raise SpecError(f"campaign.metrics: {m} needs {METRIC_NEEDS[m]}, which is not in "
                            "this build yet")
        if m not in available:
            raise SpecError(f"campaign.metrics: {m!r} is not a metric of scenario {scenario!r}; "
                            f"choose from {list(available)}")
    metrics = tuple(m for m in available if m in metrics)

    crit = _settings(Criterion, data.get("criterion"), "criterion")
    hover = _settings(HoverSettings, data.get("hover"), "hover")
    flight = _settings(FlightSettings, data.get("flight"), "flight")
    if scenario == "hover" and hover.duration_s < crit.settle_s:
        raise SpecError(f"hover.duration_s = {hover.duration_s:g} is shorter than "
                        f"criterion.settle_s = {crit.settle_s:g}")
    if scenario in FLIGHT_SCENARIOS and "intermittent" in _values(factors["fault_kind"]) and (
            0.0 in _values(factors["fault_onset_s"])
            or isinstance(factors["fault_onset_s"], Draw)
            and factors["fault_onset_s"].dist != "choice"
            and min(factors["fault_onset_s"].args, default=1.0) <= 0.0):
        raise SpecError("factors.fault_kind: an intermittent fault in a flight starts at its "
                        "onset (it freezes the servo where it is then); give fault_onset_s > 0")
    if scenario == "hover" and any(
            v >= hover.duration_s for v in _values(factors["fault_onset_s"])):
        raise SpecError(f"factors.fault_onset_s: the fault must appear before the trial ends "
                        f"(hover.duration_s = {hover.duration_s:g} s)")
    if scenario == "hover" and not hover.r_window_s <= hover.duration_s:
        raise SpecError("hover.r_window_s must not exceed hover.duration_s")
    if scenario == "hover" and hover.control_hz % hover.metrics_hz:
        raise SpecError(f"hover.metrics_hz = {hover.metrics_hz} must divide control_hz = "
                        f"{hover.control_hz}")
    if 1000 % (hover.control_hz if scenario == "hover" else flight.control_hz):
        raise SpecError("control_hz must divide the physics rate, 1000 Hz")
    mission_text = ""
    if scenario in FLIGHT_SCENARIOS:
        mission_text = _mission_text(scenario, flight, base_dir)
    if data.get("hover") is not None and scenario != "hover":
        raise SpecError(f"[hover] does not apply to scenario {scenario!r}")
    if data.get("flight") is not None and scenario not in FLIGHT_SCENARIOS:
        raise SpecError(f"[flight] does not apply to scenario {scenario!r}")

    ct = camp.get("chunk_trials", 50) if chunk_trials is None else chunk_trials
    if isinstance(ct, bool) or not isinstance(ct, int) or ct < 1:
        raise SpecError(f"campaign.chunk_trials must be a positive integer, got {ct!r}")
    name = camp.get("name", Path(source).stem if source != "<spec>" else "campaign")
    if not isinstance(name, str) or not name:
        raise SpecError(f"campaign.name must be a non-empty string, got {name!r}")
    return CampaignSpec(name=name, scenario=scenario, seed=seed, trials_per_cell=per_cell,
                        factors=factors, metrics=metrics, criterion=crit, hover=hover,
                        flight=flight, vehicle=vehicle, chunk_trials=ct,
                        mission_text=mission_text, source=source)


def _differs_from_today(f: Factor, value) -> bool:
    """A pending factor set to what today's build does anyway (e.g. oracle) is accepted."""
    vals = ((value.value,) if isinstance(value, Fixed) else
            value.values if isinstance(value, Grid) else value.args)
    ok = f.choices if f.choices is not None else ()
    return any(v not in ok for v in vals)


def _values(v: Fixed | Grid | Draw) -> tuple:
    if isinstance(v, Fixed):
        return (v.value,)
    if isinstance(v, Grid):
        return v.values
    if v.dist == "choice":
        return v.args
    return v.args if v.dist == "uniform" else ()


def _check_factor_ranges(factors: dict, vp: VehicleParams) -> None:
    lim = vp.pitch_limit_rad
    for c in _values(factors["c_rad"]):
        if not -lim <= c <= lim:
            raise SpecError(f"factors.c_rad: {c:g} rad is outside ±{lim:g} rad (α_sat)")
    for w in _values(factors["omega0"]):
        if w != "auto" and not 0.0 < w <= vp.omega_max_rad_s:
            raise SpecError(f"factors.omega0: {w:g} rad/s is outside (0, {vp.omega_max_rad_s:g}]"
                            " (ω_max)")
    for name in ("servo_cutoff_hz", "gust_std_m_s"):
        if name in factors and any(v < 0.0 for v in _values(factors[name])):
            raise SpecError(f"factors.{name}: must be >= 0")
    if "gust_time_constant_s" in factors and any(
            v <= 0.0 for v in _values(factors["gust_time_constant_s"])):
        raise SpecError("factors.gust_time_constant_s: must be > 0")
    if "fault_onset_s" in factors and any(v < 0.0 for v in _values(factors["fault_onset_s"])):
        raise SpecError("factors.fault_onset_s: must be >= 0")
    for name in MISMATCH_FIELDS:
        if name in factors and any(v <= -1.0 for v in _values(factors[name])):
            raise SpecError(f"factors.{name}: must be > -1 (the plant's value is nominal x "
                            "(1 + it))")
        if name in factors and isinstance(factors[name], Draw) and \
                factors[name].dist == "normal":
            raise SpecError(f"factors.{name}: a normal draw can reach -1 (a massless plant); "
                            "use uniform or choice")
    if "gust_start_s" in factors and any(v < 0.0 for v in _values(factors["gust_start_s"])):
        raise SpecError("factors.gust_start_s: must be >= 0")
    if "gust_duration_s" in factors and any(
            v <= 0.0 for v in _values(factors["gust_duration_s"])):
        raise SpecError("factors.gust_duration_s: must be > 0")
    if any(v < -60.0 for v in _values(factors["snr_db"])):
        raise SpecError("factors.snr_db: must be above -60 dB (or inf)")


def _mission_text(scenario: str, flight: FlightSettings, base_dir: Path | None) -> str:
    if scenario == "square":
        if flight.mission:
            raise SpecError("flight.mission: the square scenario flies the paper's square; use "
                            "scenario = 'mission' for another mission")
        from cvpp_sitl.apps.flight import SQUARE_PLAN

        return SQUARE_PLAN.read_text(encoding="utf-8")
    if not flight.mission:
        raise SpecError("flight.mission: the mission scenario needs a mission file path")
    path = Path(flight.mission)
    if not path.is_absolute() and base_dir is not None:
        path = base_dir / path
    from cvpp_sitl.autopilot.mission import load_mission

    try:
        load_mission(path)
    except ValueError as exc:
        raise SpecError(f"flight.mission: {exc}") from None
    return path.read_text(encoding="utf-8")
