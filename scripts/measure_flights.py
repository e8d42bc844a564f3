"""Fly the cases of docs/controller.md §4 and print their figures (one line per case).

Run from the repository: ``.venv/bin/python scripts/measure_flights.py``. Each line shows the
``cvpp-sitl fly missions/square.plan --no-log --json --fault-knowledge oracle ARGS`` arguments
it ran, so any row can be rerun alone (the fault known from the start, as the paper assumes;
docs/fdi.md for the onboard detector).
"""

import json
import subprocess

KEYS = ("mission_complete", "landed", "crashed", "tracking_rmse_m", "tracking_rmse_3d_m",
        "max_tracking_error_m", "max_tracking_error_3d_m", "max_path_deviation_3d_m",
        "landing_error_m", "hover_yaw_rate_rad_s", "r_star_rad_s", "fault_altitude_loss_m",
        "navigation_error_rms_m", "estimate_tracking_rmse_3d_m", "hover_yaw_rate_converged",
        "omega0_rad_s")
E1 = ["--stuck-prop", "1", "--stuck-angle", "0.18", "--omega0", "707.7"]
AUTO = ["--stuck-prop", "1", "--omega0", "auto"]
WINDY = ["--hover-s", "0", "--wind", "5,270", "--turbulence", "light"]
MIDFLIGHT = ["--fault-at-s", "8", "--hover-s", "10"]
CASES = {
    "exp1 state truth": E1 + ["--sensors", "state"],
    **{f"exp1 20dB s{k}": E1 + ["--noise", "--seed", str(k)] for k in range(3)},
    "healthy state": ["--sensors", "state", "--hover-s", "0"],
    "auto state": AUTO + ["--stuck-angle", "0.18", "--sensors", "state"],
    "auto 20dB": AUTO + ["--stuck-angle", "0.18", "--noise"],
    "auto c0.10": AUTO + ["--stuck-angle", "0.10", "--sensors", "state"],
    "auto c0.05": AUTO + ["--stuck-angle", "0.05", "--sensors", "state"],
    **{f"exp1 avionics s{k}": E1 + ["--hover-s", "0", "--seed", str(k)] for k in range(3)},
    "exp1 avionics hover60 s0": E1 + ["--seed", "0"],
    **{f"judged s{k}": E1 + WINDY + ["--seed", str(k)] for k in range(3)},
    "judged noise": E1 + WINDY + ["--noise"],
    "midflight p1 0.18": ["--stuck-prop", "1", "--stuck-angle", "0.18", *MIDFLIGHT,
                          "--sensors", "state"],
    "midflight p3 0.25": ["--stuck-prop", "3", "--stuck-angle", "0.25", *MIDFLIGHT,
                          "--sensors", "state"],
    "midflight p1 frozen": ["--stuck-prop", "1", *MIDFLIGHT, "--sensors", "state"],
    "midflight p1 avionics": ["--stuck-prop", "1", "--stuck-angle", "0.18", *MIDFLIGHT],
}


def fly(args):
    out = subprocess.run([".venv/bin/cvpp-sitl", "fly", "missions/square.plan", "--no-log",
                          "--json", "--fault-knowledge", "oracle", *args],
                         capture_output=True, text=True)
    if out.returncode:
        return {"error": out.stderr.strip()}
    d = json.loads(out.stdout)
    return {k: round(d[k], 4) if isinstance(d.get(k), float) else d.get(k) for k in KEYS}


for name, args in CASES.items():
    print(name, "|", " ".join(args), "|", json.dumps(fly(args)), flush=True)
