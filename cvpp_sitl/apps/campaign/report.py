"""The campaign report: the survival envelope against the theory, r against r*, failure clusters.

:func:`write_report` reads a results folder (:mod:`.results`) and writes PNGs and one
self-contained ``report.html`` (the PNGs embedded as data URIs, no external files):

1. **Survival envelope** per stuck propeller: the survival rate of each (c, ω0) cell as a heat
   map, the closed-loop counterpart of the paper's Fig. 3, with the theory drawn on it: c_min of
   eq. (17), c† of eq. (22), α_sat, the lower end of the admissible ω0 interval of eq. (16)
   (ω0 ≥ √(mg / (2 k1 (α_sat + c)))), ω_max, and the zero-spin speed ω0* of eq. (20).
   ``omega0 = 'auto'`` cells, whose ω0 depends on c, are drawn as markers on the same map.
2. **r against r***: the mean simulated yaw rate of each cell against eq. (14)'s r*, with the
   diagonal; the colour is the trial's length over the spin-up time constant Iz / (kγ |r*|)
   (r approaches r* as tanh(t/τ) from rest, so short trials of small |r*| sit below it).
3. **Failure clusters**: the failure rate per value (grid factors) or per quintile (drawn
   factors) of every input that varies, sorted, and the failed trials over the two drawn
   factors that separate failure best.
4. **Detection delay** distributions, when the results have them (issue 9's detector).
"""

from __future__ import annotations

import base64
import html
import json
import math
from pathlib import Path

import numpy as np

from .results import ResultsDir

_INPUT_SKIP = {"trial", "cell", "rep"}


def _columns(table) -> dict[str, np.ndarray]:
    out = {}
    for name in table.column_names:
        col = table.column(name)
        try:
            out[name] = col.to_numpy(zero_copy_only=False)
        except Exception:  # noqa: BLE001 - strings
            out[name] = np.asarray(col.to_pylist(), dtype=object)
    return out


def cell_table(cols: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """Per-cell aggregates: prop, c, ω0 (target), auto, trials, survival rate, mean r, r*."""
    cells, first, inv = np.unique(cols["cell"], return_index=True, return_inverse=True)
    count = np.bincount(inv).astype(float)

    surv = cols["survived"].astype(bool) if "survived" in cols else np.ones(len(inv), bool)

    def mean(name, only_survived=False):
        v = cols[name].astype(float)
        ok = np.isfinite(v) & (surv if only_survived else True)
        s = np.bincount(inv, weights=np.where(ok, v, 0.0))
        n = np.bincount(inv, weights=ok.astype(float))
        with np.errstate(invalid="ignore", divide="ignore"):
            return s / n

    out = {"cell": cells, "trials": count, "prop": cols["prop"][first],
           "c_rad": cols["c_rad"][first], "omega0_rad_s": cols["omega0_rad_s"][first],
           "omega0_auto": cols["omega0_auto"][first], "admissible": cols["admissible"][first]}
    for name in ("survived", "crashed", "mean_r_rad_s", "spin_balance_r_rad_s", "r_star_rad_s",
                 "max_deviation_m", "settle_time_s"):
        if name in cols:
            out[name] = mean(name, only_survived=name in ("mean_r_rad_s",
                                                          "spin_balance_r_rad_s"))
    return out


def write_report(results: str | Path, out: str | Path) -> dict:
    """Write the PNGs and report.html of ``results`` into ``out``; returns what it wrote."""
    import matplotlib

    matplotlib.use("Agg")

    rd = ResultsDir(results)
    manifest = rd.manifest()
    if manifest is None:
        from .spec import SpecError

        raise SpecError(f"{results}: no campaign.json (not a campaign results folder)")
    table = rd.read()
    cols = _columns(table)
    theory = manifest["theory"]
    spec = manifest["spec"]
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    cells = cell_table(cols)
    figures: list[tuple[str, str, str]] = []  # (file, title, caption)
    findings = _findings(cols, cells, theory, spec)
    f = _envelope(cells, theory, spec, out)
    if f:
        figures.append(f)
    f = _r_vs_rstar(cells, theory, spec, out)
    if f:
        figures.append(f)
    f = _failures(cols, spec, out)
    if f:
        figures.append(f)
    f = _detection(cols, out)
    if f:
        figures.append(f)
    clusters = failure_clusters(cols, spec)
    html_path = out / "report.html"
    page = _html(manifest, cols, cells, figures, findings, clusters)
    html_path.write_text(embed_images(page, out), encoding="utf-8")
    info = {"html": str(html_path), "png": [str(out / f[0]) for f in figures],
            "findings": findings, "trials": int(table.num_rows), "cells": int(len(cells["cell"])),
            "clusters": clusters[:10]}
    (out / "report.json").write_text(json.dumps(_jsonable(info), indent=2), encoding="utf-8")
    return info


def _jsonable(obj):
    if isinstance(obj, dict):
        return {k: _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, (np.floating, float)):
        return None if not math.isfinite(float(obj)) else float(obj)
    if isinstance(obj, np.integer):
        return int(obj)
    if isinstance(obj, np.bool_):
        return bool(obj)
    return obj


# --- theory on the (c, ω0) plane ------------------------------------------------------------------

def omega0_lower_rad_s(theory: dict, c: np.ndarray) -> np.ndarray:
    """Lower end of the admissible ω0 interval, eq. (16): √(mg / (2 k1 (α_sat + c)))."""
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.sqrt(theory["weight_n"] / (2.0 * theory["k1_force"]
                                             * (theory["alpha_sat_rad"] + c)))


def omega0_zero_spin_rad_s(theory: dict, c: np.ndarray) -> np.ndarray:
    """ω0* of eq. (20): √(mg / (4 k1 c)), nan for c <= 0."""
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(c > 0, np.sqrt(theory["weight_n"] / (4.0 * theory["k1_force"]
                                                             * np.where(c > 0, c, 1.0))), np.nan)


def _findings(cols, cells, theory, spec) -> list[str]:
    out = []
    n = len(cols["trial"])
    out.append(f"{n} trials in {len(cells['cell'])} cells, scenario {spec['scenario']}")
    if "survived" not in cols:
        return out
    surv = cols["survived"].astype(bool)
    adm = cols["admissible"].astype(bool)
    out.append(f"survived: {100 * surv.mean():.2f} % overall")
    if adm.any():
        out.append(f"inside the admissible interval of eq. (16): {adm.sum()} trials, "
                   f"{100 * surv[adm].mean():.2f} % survived")
    if (~adm).any():
        out.append(f"outside it (no equilibrium: c < c_min, or ω0 too low for c): "
                   f"{(~adm).sum()} trials, {100 * surv[~adm].mean():.2f} % survived")
    c = cols["c_rad"].astype(float)
    lim = theory["alpha_sat_rad"]
    below = c < theory["c_min_rad"]
    if below.any():
        out.append(f"c < c_min = {theory['c_min_rad']:.4f} rad (eq. (17)): {below.sum()} trials, "
                   f"{100 * surv[below].mean():.2f} % survived")
    near = c > lim - 0.1 * lim
    if near.any():
        out.append(f"c within 10 % of α_sat = {lim:.4f} rad: {near.sum()} trials, "
                   f"{100 * surv[near].mean():.2f} % survived")
    if "mean_r_rad_s" in cells:
        ok = np.isfinite(cells["r_star_rad_s"]) & np.isfinite(cells["mean_r_rad_s"])
        ok &= cells["survived"] > 0.5
        if ok.any():
            err = cells["mean_r_rad_s"][ok] - cells["r_star_rad_s"][ok]
            med = float(np.median(np.abs(err)))
            out.append(f"r vs r* over {ok.sum()} admissible cells where most trials survived: "
                       f"median |r − r*| = {med:.4f} rad/s, "
                       f"largest {np.max(np.abs(err)):.4f} rad/s"
                       + (" (the mean r of a short trial has not spun up yet: see the plot)"
                          if med > 0.02 else ""))
        if "spin_balance_r_rad_s" in cells:
            ok &= np.isfinite(cells["spin_balance_r_rad_s"])
            err = cells["spin_balance_r_rad_s"][ok] - cells["r_star_rad_s"][ok]
            if ok.any():
                out.append(f"spin equilibrium of the measured yaw moment vs r*: median "
                           f"|r_eq − r*| = {np.median(np.abs(err)):.4f} rad/s, largest "
                           f"{np.max(np.abs(err)):.4f} rad/s")
    return out


def _save(fig, out: Path, name: str) -> str:
    import matplotlib.pyplot as plt

    fig.savefig(out / name, dpi=100)
    plt.close(fig)
    return name


def _envelope(cells, theory, spec, out: Path):
    import matplotlib.pyplot as plt

    if "survived" not in cells:
        return None
    props = sorted(set(cells["prop"].tolist()))
    c_all = cells["c_rad"].astype(float)
    if len(set(c_all.tolist())) < 2:
        return None
    ncol = min(2, len(props))
    nrow = math.ceil(len(props) / ncol)
    fig, axes = plt.subplots(nrow, ncol, figsize=(6.2 * ncol, 4.8 * nrow), squeeze=False)
    cmin, cdag, lim, wmax = (theory["c_min_rad"], theory["c_dagger_rad"],
                             theory["alpha_sat_rad"], theory["omega_max_rad_s"])
    mesh = None
    for ax, p in zip(axes.flat, props, strict=False):
        sel = cells["prop"] == p
        fixed = sel & ~cells["omega0_auto"].astype(bool)
        auto = sel & cells["omega0_auto"].astype(bool)
        if fixed.any():
            cs = np.unique(c_all[fixed])
            ws = np.unique(cells["omega0_rad_s"][fixed])
            grid = np.full((len(ws), len(cs)), np.nan)
            ic = np.searchsorted(cs, c_all[fixed])
            iw = np.searchsorted(ws, cells["omega0_rad_s"][fixed])
            grid[iw, ic] = cells["survived"][fixed]
            mesh = ax.pcolormesh(_edges(cs), _edges(ws), grid, cmap="RdYlGn", vmin=0, vmax=1,
                                 shading="flat")
        if auto.any():
            mesh = ax.scatter(c_all[auto], cells["omega0_rad_s"][auto],
                              c=cells["survived"][auto], cmap="RdYlGn", vmin=0, vmax=1,
                              marker="s", edgecolors="k", linewidths=0.5, s=30,
                              label="ω0 = auto")
        lo_c, hi_c = float(c_all.min()), float(c_all.max())
        cc = np.linspace(min(lo_c, cmin), hi_c, 400)
        ax.plot(cc, omega0_lower_rad_s(theory, cc), "k-", lw=1.5,
                label="admissible ω0 lower end, eq. (16)")
        ax.axhline(wmax, color="k", ls="--", lw=1, label="ω_max")
        ax.plot(cc, omega0_zero_spin_rad_s(theory, cc), "b:", lw=1.5, label="zero spin ω0*, "
                "eq. (20)")
        ax.axvline(cmin, color="m", ls="-.", lw=1.2, label=f"c_min = {cmin:.3f}, eq. (17)")
        ax.axvline(cdag, color="b", ls="--", lw=1.2, label=f"c† = {cdag:.4f}, eq. (22)")
        ax.axvline(lim, color="gray", ls="-", lw=1, label=f"α_sat = {lim:.4f}")
        ws_all = cells["omega0_rad_s"][sel]
        pad_c = 0.03 * (hi_c - lo_c)
        ax.set_xlim(lo_c - pad_c, max(hi_c, lim) + pad_c)
        pad_w = 0.05 * (ws_all.max() - ws_all.min() + 1.0)
        ax.set_ylim(ws_all.min() - pad_w, max(ws_all.max(), wmax) + pad_w)
        ax.set_xlabel("stuck angle c [rad]")
        ax.set_ylabel("ω0 [rad/s]")
        ax.set_title(f"propeller {p}: survival rate per cell")
    for ax in list(axes.flat)[len(props):]:
        ax.axis("off")
    axes.flat[0].legend(loc="lower left", fontsize=7)
    if mesh is not None:
        fig.colorbar(mesh, ax=axes, shrink=0.8, label="survival rate")
    fig.suptitle(f"Survival envelope ({spec['scenario']}; "
                 f"{spec['trials_per_cell']} trials per cell)")
    return (_save(fig, out, "envelope.png"), "Survival envelope over (c, ω0)",
            "Survival rate of each cell; black: the admissible interval's lower end (eq. (16)), "
            "dashed: ω_max; blue dotted: zero-spin ω0* (eq. (20)); vertical: c_min (eq. (17)), "
            "c† (eq. (22)), α_sat.")


def _edges(v: np.ndarray) -> np.ndarray:
    v = np.asarray(v, dtype=float)
    if len(v) == 1:
        return np.array([v[0] - 0.5, v[0] + 0.5]) * (1 if v[0] == 0 else 1)
    mid = 0.5 * (v[1:] + v[:-1])
    return np.concatenate([[v[0] - (mid[0] - v[0])], mid, [v[-1] + (v[-1] - mid[-1])]])


def _r_vs_rstar(cells, theory, spec, out: Path):
    import matplotlib.pyplot as plt

    if "mean_r_rad_s" not in cells or "r_star_rad_s" not in cells:
        return None
    ok = np.isfinite(cells["r_star_rad_s"]) & np.isfinite(cells["mean_r_rad_s"])
    if "survived" in cells:
        ok &= cells["survived"] > 0.5
    if not ok.any():
        return None
    rs, r = cells["r_star_rad_s"][ok], cells["mean_r_rad_s"][ok]
    if spec["scenario"] == "hover":
        t_s = float(spec["hover"]["duration_s"]) - 0.5 * float(spec["hover"]["r_window_s"])
    else:
        t_s = float(spec["flight"]["hover_s"])
    tau_num = theory["spin_time_constant_num"]  # τ = Iz / (kγ |r*|)
    ratio = t_s * np.abs(rs) / tau_num
    balance = "spin_balance_r_rad_s" in cells
    fig, axes = plt.subplots(1, 2 if balance else 1, figsize=(12.4 if balance else 6.4, 5.6),
                             squeeze=False)
    lo, hi = min(rs.min(), r.min()), max(rs.max(), r.max())
    ax = axes[0, 0]
    sc = ax.scatter(rs, r, c=np.minimum(ratio, 3.0), cmap="viridis", s=12, vmin=0, vmax=3)
    ax.plot([lo, hi], [lo, hi], "k--", lw=1, label="r = r*")
    rr = np.linspace(lo, hi, 200)
    ax.plot(rr, rr * np.tanh(t_s * np.abs(rr) / tau_num), "r:", lw=1,
            label=f"r* tanh(t/τ) at t = {t_s:g} s: spin-up from rest")
    fig.colorbar(sc, ax=ax, label="t / τ, τ = Iz / (kγ |r*|) (capped at 3)")
    ax.set_xlabel("theory r*, eq. (14) [rad/s]")
    ax.set_ylabel("simulated mean r [rad/s]")
    ax.set_title(f"(a) mean r over the last {_window_text(spec)}, {ok.sum()} cells")
    ax.legend(loc="upper left", fontsize=8)
    ax.grid(alpha=0.3)
    if balance:
        ax = axes[0, 1]
        rb = cells["spin_balance_r_rad_s"][ok]
        ax.scatter(rs, rb, s=12, color="tab:blue")
        lo2, hi2 = min(lo, np.nanmin(rb)), max(hi, np.nanmax(rb))
        ax.plot([lo2, hi2], [lo2, hi2], "k--", lw=1, label="r = r*")
        ax.set_xlabel("theory r*, eq. (14) [rad/s]")
        ax.set_ylabel("simulated spin equilibrium [rad/s]")
        ax.set_title("(b) rate balancing the measured yaw moment (Iz ṙ + kγ r|r|)")
        ax.legend(loc="upper left", fontsize=8)
        ax.grid(alpha=0.3)
    fig.tight_layout()
    return (_save(fig, out, "r_vs_rstar.png"), "Simulated r against theory r*",
            "Each point a cell where most trials survived, averaged over its surviving trials. "
            "(a) the measured mean yaw rate: it approaches r* from rest as tanh(t/τ), so cells "
            "of small t/τ have not spun up yet (red dotted). (b) the yaw rate at which the yaw "
            "moment the closed loop actually produces over the window balances the rotational "
            "drag, as eq. (12) does for u4*: where the trial is too short for r to reach r*, "
            "this is where it is heading.")


def _window_text(spec) -> str:
    if spec["scenario"] == "hover":
        return f"{spec['hover']['r_window_s']:g} s"
    return "hover hold"


def _varying_inputs(cols, spec) -> list[str]:
    names = []
    for name, form in spec["factors"].items():
        if "fixed" in form:
            continue
        key = "omega0_rad_s" if name == "omega0" else name
        if key in cols:
            names.append(key)
    return names


def failure_clusters(cols, spec, top: int = 12) -> list[dict]:
    """Failure rate per value / quintile of each varying input, highest first."""
    if "survived" not in cols:
        return []
    fail = ~cols["survived"].astype(bool)
    out = []
    for name in _varying_inputs(cols, spec):
        v = cols[name]
        if v.dtype == object:
            keys = v.astype(str)
            groups = [(k, keys == k) for k in sorted(set(keys))]
        else:
            v = v.astype(float)
            uniq = np.unique(v)
            if len(uniq) <= 12:
                groups = [(f"{u:g}", v == u) for u in uniq]
            else:
                qs = np.quantile(v, [0, 0.2, 0.4, 0.6, 0.8, 1.0])
                groups = []
                for i in range(5):
                    sel = (v >= qs[i]) & ((v <= qs[i + 1]) if i == 4 else (v < qs[i + 1]))
                    groups.append((f"[{qs[i]:.3g}, {qs[i + 1]:.3g}]", sel))
        for label, sel in groups:
            if sel.sum():
                out.append({"factor": name, "values": label, "trials": int(sel.sum()),
                            "failure_rate": float(fail[sel].mean())})
    out.sort(key=lambda d: (-d["failure_rate"], -d["trials"]))
    return out[:top]


def _failures(cols, spec, out: Path):
    import matplotlib.pyplot as plt

    if "survived" not in cols:
        return None
    fail = ~cols["survived"].astype(bool)
    drawn = [n for n, form in spec["factors"].items()
             if not ({"fixed", "grid"} & set(form)) and n in cols
             and cols[n].dtype != object]
    if len(drawn) < 2 or not fail.any():
        return None
    # trials of cells where most survive: there the failures depend on the trial's own inputs
    cell_rate = _cell_rates(cols["cell"], ~fail)
    sel = cell_rate >= 0.5
    if not (fail & sel).any():
        sel = np.ones_like(fail)
    # the two drawn inputs whose quintiles spread the failure rate most
    spread = []
    for n in drawn:
        v = cols[n].astype(float)[sel]
        qs = np.quantile(v, np.linspace(0, 1, 6))
        idx = np.clip(np.searchsorted(qs, v, side="right") - 1, 0, 4)
        rates = [fail[sel][idx == i].mean() for i in range(5) if (idx == i).any()]
        spread.append((max(rates) - min(rates), n))
    spread.sort(reverse=True)
    (_, xn), (_, yn) = spread[0], spread[1]
    x, y = cols[xn].astype(float)[sel], cols[yn].astype(float)[sel]
    f = fail[sel]
    fig, ax = plt.subplots(figsize=(6.4, 6))
    keep = np.flatnonzero(~f)
    if len(keep) > 20000:
        keep = keep[:: len(keep) // 20000 + 1]
    ax.scatter(x[keep], y[keep], s=3, color="0.7", label=f"survived ({(~f).sum()})")
    ax.scatter(x[f], y[f], s=8, marker="x", color="r", label=f"failed ({f.sum()})")
    ax.set_xlabel(xn)
    ax.set_ylabel(yn)
    ax.set_title("Failed trials in cells where most survive", fontsize=10)
    ax.legend(loc="upper right", fontsize=8)
    ax.grid(alpha=0.3)
    return (_save(fig, out, "failures.png"), "Failure clusters",
            f"Trials of the cells where at least half survive (there a failure depends on the "
            f"trial's own inputs), over {xn} and {yn}, the drawn inputs whose quintiles spread "
            "the failure rate most.")


def _cell_rates(cell: np.ndarray, ok: np.ndarray) -> np.ndarray:
    """Each trial's cell survival rate (per trial, shape of ``cell``)."""
    _, inv = np.unique(cell, return_inverse=True)
    rate = np.bincount(inv, weights=ok.astype(float)) / np.bincount(inv)
    return rate[inv]


def _detection(cols, out: Path):
    """Detection delay distributions (fault_knowledge = detect), one per fault kind."""
    import matplotlib.pyplot as plt

    if "detection_delay_s" not in cols:
        return None
    d = cols["detection_delay_s"].astype(float)
    if "fault_knowledge" in cols:
        tried = cols["fault_knowledge"] == "detect"
    else:
        tried = np.isfinite(d)
    if not np.isfinite(d[tried]).any():
        return None
    kinds = cols["fault_kind"] if "fault_kind" in cols else np.full(len(d), "fault")
    fig, ax = plt.subplots(figsize=(6.8, 4.2))
    finite = d[tried & np.isfinite(d)]
    bins = np.linspace(0.0, max(float(np.percentile(finite, 99.5)), 1e-3) * 1.05, 40)
    notes = []
    for kind in sorted(set(kinds[tried])):
        sel = tried & (kinds == kind)
        dk = d[sel & np.isfinite(d)]
        n = int(sel.sum())
        notes.append(f"{kind}: {len(dk)}/{n} detected"
                     + (f", p50 {np.percentile(dk, 50):.3f} s, p99 {np.percentile(dk, 99):.3f} s"
                        if len(dk) else ""))
        if len(dk):
            ax.hist(np.clip(dk, 0.0, bins[-1]), bins=bins, histtype="step", lw=1.5,
                    label=f"{kind} ({len(dk)})")
    ax.set_xlabel("detection delay: first departure from healthy after the onset [s]")
    ax.set_ylabel("trials")
    ax.legend(fontsize=8)
    p50, p99 = np.percentile(finite, [50, 99])
    ax.set_title(f"Detection delay (fault_knowledge = detect): p50 {p50:.3f} s, "
                 f"p99 {p99:.3f} s", fontsize=9)
    caption = "; ".join(notes)
    if "isolated_prop" in cols and "prop" in cols:
        right = int(np.sum(tried & (cols["isolated_prop"] == cols["prop"])))
        caption += f". Right propeller isolated at the end: {right}/{int(tried.sum())}"
    if "false_alarms" in cols:
        caption += f"; false alarms before the onset: {int(np.sum(cols['false_alarms'][tried]))}"
    return (_save(fig, out, "detection_delay.png"), "Detection delay", caption)


# --- HTML ---------------------------------------------------------------------------------------

def _html(manifest, cols, cells, figures, findings, clusters) -> str:
    e = html.escape
    spec = manifest["spec"]
    parts = [
        "<!doctype html><html><head><meta charset='utf-8'>",
        f"<title>cvpp-sitl campaign {e(spec['name'])}</title>",
        "<style>body{font-family:sans-serif;max-width:1100px;margin:2em auto;color:#222}"
        "table{border-collapse:collapse;margin:1em 0}td,th{border:1px solid #ccc;"
        "padding:3px 8px;text-align:right}th{background:#eee}img{max-width:100%}"
        "code{background:#f4f4f4}</style></head><body>",
        f"<h1>Campaign <code>{e(spec['name'])}</code></h1>",
        f"<p>Scenario <b>{e(spec['scenario'])}</b>, seed {spec['seed']}, {spec['trials']} "
        f"trials in {spec['cells']} cells, digest <code>{e(manifest['digest'][:16])}</code>, "
        f"cvpp-sitl {e(manifest.get('cvpp_sitl', '?'))}.</p>",
        "<h2>Findings</h2><ul>", *[f"<li>{e(x)}</li>" for x in findings], "</ul>",
    ]
    if "detection_delay_s" not in cols or not np.isfinite(
            cols["detection_delay_s"].astype(float)).any():
        parts.append("<p><i>Detection delay: none in these results (fault_knowledge = oracle: "
                     "the controller knows the fault at onset, as in the paper; "
                     "fault_knowledge = 'detect' runs the onboard detector).</i></p>")
    parts.append(_survival_table(cols))
    for name, title, caption in figures:
        parts.append(f"<h2>{e(title)}</h2><p>{e(caption)}</p><img src='{{{name}}}'>")
    if clusters:
        parts.append("<h2>Where failures concentrate</h2><table><tr><th>input</th>"
                     "<th>values</th><th>trials</th><th>failure rate</th></tr>")
        for c in clusters:
            parts.append(f"<tr><td>{e(c['factor'])}</td><td>{e(c['values'])}</td>"
                         f"<td>{c['trials']}</td><td>{100 * c['failure_rate']:.2f} %</td></tr>")
        parts.append("</table>")
    parts.append("<h2>Spec</h2><pre>" + e(json.dumps(spec, indent=2)) + "</pre>")
    parts.append("<h2>Theory</h2><pre>" + e(json.dumps(manifest["theory"], indent=2))
                 + "</pre></body></html>")
    return "\n".join(parts)


def _survival_table(cols) -> str:
    if "survived" not in cols:
        return ""
    surv = cols["survived"].astype(bool)
    adm = cols["admissible"].astype(bool)
    rows = ["<table><tr><th>propeller</th><th>trials</th><th>survived</th>"
            "<th>admissible: survived</th><th>inadmissible: survived</th></tr>"]
    for p in sorted(set(cols["prop"].tolist())):
        s = cols["prop"] == p

        def pct(m):
            return f"{100 * surv[m].mean():.2f} % of {m.sum()}" if m.any() else "–"

        rows.append(f"<tr><td>{p}</td><td>{s.sum()}</td><td>{pct(s)}</td>"
                    f"<td>{pct(s & adm)}</td><td>{pct(s & ~adm)}</td></tr>")
    rows.append("</table>")
    return "\n".join(rows)


def embed_images(page: str, folder: Path) -> str:
    """Replace ``{name.png}`` placeholders by data URIs (the page needs no other file)."""
    for p in folder.glob("*.png"):
        uri = "data:image/png;base64," + base64.b64encode(p.read_bytes()).decode()
        page = page.replace("{" + p.name + "}", uri)
    return page
