"""Plot why the onboard detector decided, from a flight log (``cvpp-sitl fly --plot-fdi PNG``).

Around the first fault injection of the log (the /fault topic), four panels in simulated time:
the faulty servo's commanded and actual pitch (/controller/output, /plant/state), the residual
(unexplained roll and pitch accelerations of /fdi/residual) with its detection threshold, the
motor load residual, and, while the onset regression runs, each propeller's lead: its evidence
L_i minus the best of the other propellers' and of an unknown torque's, against the lead needed
to isolate; vertical lines at the injection, the detection and the isolation (/fdi/event).
"""

from __future__ import annotations

import os

import numpy as np

from cvpp_sitl.logs.logtools import open_log


def plot_fdi(log_path: str | os.PathLike, png: str | os.PathLike,
             window_s: tuple[float, float] = (-0.05, 0.3), detect_sigma: float | None = None,
             title: str = "") -> dict:
    """Draw the PNG; returns the times found (onset, detection, isolation [s])."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from cvpp_sitl.control.fdi import FdiConfig

    log = open_log(log_path, ["/fault", "/fdi/event", "/fdi/residual", "/plant/state",
                              "/controller/output"])
    faults = [(t, v) for t, v in log.json_messages("/fault") if v.get("event") == "inject"]
    if not faults:
        raise ValueError(f"{log_path}: no fault injection in the log")
    t0_us, fault = faults[0]
    prop = int(fault["prop"])
    events = {v["event"]: t for t, v in log.json_messages("/fdi/event")[::-1]
              if t >= t0_us}  # the first of each kind after the injection
    res = log.arrays("/fdi/residual")
    if res is None:
        raise ValueError(f"{log_path}: no /fdi/residual (a flight with fault knowledge detect)")
    state = log.arrays("/plant/state")
    ctl = log.arrays("/controller/output")
    lo, hi = t0_us + window_s[0] * 1e6, t0_us + window_s[1] * 1e6

    def sel(a):
        m = (a["now_us"] >= lo) & (a["now_us"] <= hi)
        return m, (a["now_us"][m] - t0_us) * 1e-3

    fig, axes = plt.subplots(4, 1, figsize=(8, 9), sharex=True)
    m, t = sel(ctl)
    axes[0].step(t, ctl["pitch_cmd_rad"][m, prop - 1], where="post", label="commanded")
    m, t = sel(state)
    axes[0].plot(t, state["pitch_rad"][m, prop - 1], label="actual (truth)")
    axes[0].set_ylabel(f"α{prop} [rad]")
    m, t = sel(res)
    sigma = res["residual_sigma_rad_s2"][m]
    k = detect_sigma or FdiConfig().detect_sigma
    for j, name in enumerate(("roll ṗ", "pitch q̇")):
        axes[1].plot(t, res["residual_rad_s2"][m, j], color=f"C{j}", label=name)
        # the threshold of each axis (the noise's σ and the model error of the manoeuvre)
        axes[1].plot(t, k * sigma[:, j], ":", color=f"C{j}", lw=0.8,
                     label=f"±{k:g}σ" if j == 0 else None)
        axes[1].plot(t, -k * sigma[:, j], ":", color=f"C{j}", lw=0.8)
    axes[1].set_ylabel("residual [rad/s²]")
    axes[2].plot(t, res["load_residual_n_m"][m], color="C3", label="motor load (eq. (4))")
    axes[2].set_ylabel("load residual [N·m]")
    on = res["onset_llr"][m]
    torque = res["onset_llr_torque"][m]
    axis = (1, 0, 1, 0)  # the body axis each propeller turns (q for 1, 3; p for 2, 4)
    running = np.any(on != 0.0, axis=1)
    for i in range(4):
        others = np.delete(on, i, axis=1).max(axis=1)
        lead = on[:, i] - np.maximum(others, torque[:, axis[i]])
        axes[3].plot(t[running], lead[running], ".-", ms=3, label=f"propeller {i + 1}")
    axes[3].axhline(FdiConfig().separation_llr, color="k", ls=":", lw=0.8, label="to isolate")
    axes[3].set_ylim(-60, 60)
    axes[3].set_ylabel("lead of each\nhypothesis (L)")
    axes[3].set_xlabel("time after the injection [ms]")
    marks = {"injection": t0_us, "detected": events.get("detected"),
             "isolated": events.get("isolated")}
    for ax in axes:
        for name, tm in marks.items():
            if tm is not None:
                ax.axvline((tm - t0_us) * 1e-3, color="grey", lw=0.7, ls="-." if
                           name == "injection" else "-")
        ax.grid(alpha=0.3)
        ax.legend(loc="upper left", fontsize=7, ncol=5)
    kind = fault.get("kind", "")
    fig.suptitle(title or f"propeller {prop} {kind} at {fault['angle_rad']:.3f} rad: "
                 f"detected {_ms(marks, 'detected')}, isolated {_ms(marks, 'isolated')}",
                 fontsize=10)
    fig.tight_layout()
    fig.savefig(png, dpi=80)
    plt.close(fig)
    return {name: None if tm is None else (tm - t0_us) * 1e-6 for name, tm in marks.items()}


def _ms(marks: dict, name: str) -> str:
    tm = marks.get(name)
    return "never" if tm is None else f"{(tm - marks['injection']) * 1e-3:.0f} ms later"
