"""``cvpp-sitl campaign SPEC``: a sweep of many trials on Dask; ``campaign report RESULTS``.

``campaign SPEC`` runs the campaign a TOML/YAML spec describes (docs/campaign.md) on a local Dask
cluster of worker processes (``--workers N``, default one per CPU), on a running cluster
(``--scheduler tcp://HOST:PORT``) or in this process (``--in-process``), writing one Parquet
file per finished chunk under ``--out`` (default ``campaigns/NAME``). Run it again after an
interruption and it resumes. ``campaign report RESULTS`` draws the envelope, r against r*,
failure clusters, and writes PNGs and a self-contained ``report.html`` beside the results.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from . import UsageError


def add_parser(subparsers) -> argparse.ArgumentParser:
    p = subparsers.add_parser(
        "campaign", help="sweep many trials on Dask (Parquet results); 'campaign report DIR'",
        description=__doc__.splitlines()[0],
        epilog="cvpp-sitl campaign report RESULTS [--out DIR] [--json]: the report of a "
               "results folder")
    p.add_argument("spec", metavar="SPEC|report", help="campaign spec (.toml, .yaml), or "
                   "'report' followed by a results folder")
    p.add_argument("results", nargs="?", metavar="RESULTS", help="(report) the results folder")
    p.add_argument("--out", metavar="DIR", help="results folder (default campaigns/NAME); for "
                   "report: where the PNGs and report.html go (default RESULTS/report)")
    p.add_argument("--scheduler", metavar="tcp://HOST:PORT",
                   help="a running Dask scheduler (default: a local cluster of processes)")
    p.add_argument("--workers", type=int, metavar="N",
                   help="worker processes of the local cluster (default: one per CPU)")
    p.add_argument("--in-process", action="store_true",
                   help="run the chunks in this process, one after the other (no Dask)")
    p.add_argument("--chunk-trials", type=int, metavar="N",
                   help="trials per task (default: the spec's, 50); changes no result")
    p.add_argument("--no-progress", action="store_true", help="no progress bar on stderr")
    p.add_argument("--json", action="store_true", help="print one JSON object on stdout")
    p.set_defaults(func=run)
    return p


def run(args: argparse.Namespace) -> int:
    if args.spec == "report":
        return _report(args)
    if args.results is not None:
        raise UsageError(f"unexpected argument {args.results!r} (only 'report' takes RESULTS)")
    if args.scheduler is not None and (args.in_process or args.workers is not None):
        raise UsageError("--scheduler uses the cluster's workers: leave out --workers and "
                         "--in-process")
    if args.workers is not None and args.workers < 1:
        raise UsageError(f"--workers must be >= 1, got {args.workers}")
    if args.chunk_trials is not None and args.chunk_trials < 1:
        raise UsageError(f"--chunk-trials must be >= 1, got {args.chunk_trials}")
    if args.scheduler is not None and not args.scheduler.startswith(("tcp://", "tls://")):
        raise UsageError(f"--scheduler must be a Dask address tcp://HOST:PORT, got "
                         f"{args.scheduler!r}")
    from dataclasses import replace

    from cvpp_sitl.apps.campaign.runner import Campaign, ClusterLost, nan_to_none
    from cvpp_sitl.apps.campaign.spec import load_spec

    spec = load_spec(args.spec)
    if args.chunk_trials is not None:
        spec = replace(spec, chunk_trials=args.chunk_trials)
    out = Path(args.out) if args.out else Path("campaigns") / spec.name
    campaign = Campaign(spec, out)
    try:
        summary = campaign.run(scheduler=args.scheduler, workers=args.workers,
                               in_process=args.in_process, progress=not args.no_progress)
    except KeyboardInterrupt:
        done = sum(b - a for a, b in campaign.results.done())
        print(f"cvpp-sitl campaign: interrupted with {done} of {spec.trials} trials done in "
              f"{out}; run the same command again to resume", file=sys.stderr)
        return 130
    except ClusterLost as exc:
        done = sum(b - a for a, b in campaign.results.done())
        print(f"cvpp-sitl campaign: {exc}; {done} of {spec.trials} trials done in {out}; run "
              "the same command again to resume", file=sys.stderr)
        return 1
    if args.json:
        print(json.dumps(nan_to_none(summary), indent=2))
        return 0
    print(f"{summary['name']}: {summary['trials_done']}/{summary['trials']} trials "
          f"({summary['cells']} cells x {summary['trials_per_cell']}) in {out}")
    print(f"this run: {summary['trials_this_run']} trials in {summary['wall_time_s']:.1f} s "
          f"({summary['executor']}" + (f", {summary['workers']} workers" if "workers" in summary
                                       else "") + ")" + (" (resumed)" if summary["resumed"]
                                                         else ""))
    if summary.get("survival_rate") is not None:
        print(f"survived {100 * summary['survival_rate']:.1f} %; by propeller "
              + ", ".join(f"{p}: {100 * r:.1f} %" for p, r in
                          summary["survival_rate_by_prop"].items()))
    print(f"report: cvpp-sitl campaign report {out}")
    return 0


def _report(args: argparse.Namespace) -> int:
    if args.results is None:
        raise UsageError("campaign report needs the results folder: campaign report RESULTS")
    from cvpp_sitl.apps.campaign.report import write_report
    from cvpp_sitl.apps.campaign.runner import nan_to_none

    out = Path(args.out) if args.out else Path(args.results) / "report"
    info = write_report(args.results, out)
    if args.json:
        print(json.dumps(nan_to_none(info), indent=2))
        return 0
    print(f"report: {info['html']}")
    for name in info["png"]:
        print(f"  {name}")
    for line in info["findings"]:
        print(f"  {line}")
    return 0
