"""``cvpp-sitl bench``: measure speed and latency figures side by side in one run."""

from __future__ import annotations

import json


def add_parser(subparsers) -> None:
    p = subparsers.add_parser("bench", help="measure plant, batch, flight, recorder and link speed")
    p.add_argument("--json", action="store_true", help="print one JSON object on stdout")
    p.add_argument("--only", action="append", metavar="KEY",
                   help="run only these figures (repeatable), e.g. --only plant_step_us")
    p.add_argument("--judged", action="store_true",
                   help="only the figures issue 14 is judged on (run_realtime_factor, "
                        "run_realtime_factor_no_log, ready_heartbeat_s, "
                        "batch_closed_loop_vehicle_s_per_s, run_rss_mb)")
    p.set_defaults(func=run)


def run(args) -> int:
    import sys

    from cvpp_sitl.apps.kernels import ensure_built

    # the judged figures are the built kernels' steady state: build them first if none match
    # (before this process imports a kernel: its in-process figures use the build too)
    ensure_built(say=lambda line: print(line, file=sys.stderr, flush=True))
    from cvpp_sitl.apps import bench

    from . import UsageError

    sections = bench.judged_sections() if args.judged else bench.default_sections()
    if args.only:
        known = {key for key, _ in sections}
        unknown = sorted(set(args.only) - known)
        if unknown:
            raise UsageError(f"unknown figure(s) {unknown}; choose from {sorted(known)}")
        sections = [(k, f) for k, f in sections if k in args.only]
    report = bench.run_all(sections)
    if args.json:
        print(json.dumps(report, indent=2))
        return 0
    for key, value in report.items():
        if key in ("targets", "machine"):
            continue
        target = report["targets"].get(key)
        if isinstance(value, dict):
            for sub, v in value.items():
                t = report["targets"].get(f"{key}.{sub}")
                print(f"{key}[{sub}]: {v:.4g}" + (f"  (target {t['target']}, "
                      f"{'met' if t['met'] else 'NOT met'})" if t else ""))
        else:
            print(f"{key}: {value:.4g}" + (f"  (target {target['target']}, "
                  f"{'met' if target['met'] else 'NOT met'})" if target else ""))
    print("machine:", ", ".join(f"{k}={v}" for k, v in report["machine"].items()))
    return 0
