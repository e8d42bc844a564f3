"""Run a campaign's chunks on Dask (or in this process) and write each one as it finishes.

1. The results folder is prepared (or checked, on a resume) and the chunks still to run are
   planned from the finished files (:mod:`.results`).
2. The chunks go to Dask as tasks: a ``LocalCluster`` of worker processes on this machine by
   default (one thread each: the kernels are single-threaded), or the running cluster at
   ``scheduler`` (``tcp://HOST:PORT``), whose workers must have this package installed at the same
   version (checked before any task goes out). ``in_process`` runs them here, one after the
   other, without Dask.
3. Each finished chunk's rows come back to this process, which writes its Parquet file (so the
   workers need no shared file system), advances the progress bar and calls ``on_chunk``.
4. When every chunk is done, the summary is written to ``summary.json`` and returned.

An interruption (Ctrl-C) cancels the outstanding tasks and leaves the finished chunks; running
the same spec into the same folder resumes.
"""

from __future__ import annotations

import logging
import math
import os
import sys
import time
from collections.abc import Callable
from pathlib import Path

from .results import ResultsDir, plan_chunks
from .spec import CampaignSpec, SpecError
from .trials import design_gains, run_chunk


def vehicle_theory(spec: CampaignSpec) -> dict:
    """The closed forms the report draws (eqs (17), (22)), for the spec's vehicle."""
    from cvpp_sitl.model import analysis

    v = spec.vehicle_params()
    return {"c_min_rad": analysis.c_min_rad(v), "c_dagger_rad": analysis.c_dagger_rad(v),
            "alpha_sat_rad": v.pitch_limit_rad, "omega_max_rad_s": v.omega_max_rad_s,
            "weight_n": v.weight_n, "k1_force": v.k1_force,
            "spin_time_constant_num": v.inertia_z_kg_m2 / v.drag_rotational_n_m_s2}


def _worker_info() -> dict:
    """Run on each worker before any task: its package version (and a warm numba cache)."""
    import cvpp_sitl

    return {"cvpp_sitl": cvpp_sitl.__version__, "python": sys.version.split()[0]}


def run_chunk_range(spec: CampaignSpec, gains, start: int, stop: int):
    """The task: rows of trials [start, stop) (see :func:`.trials.run_chunk`)."""
    return run_chunk(spec, list(range(start, stop)), gains)


class Campaign:
    """Runs one spec into one results folder; see the module docstring."""

    def __init__(self, spec: CampaignSpec, out: str | Path):
        self.spec = spec
        self.results = ResultsDir(out)

    def run(self, *, scheduler: str | None = None, workers: int | None = None,
            in_process: bool = False, progress: bool = True,
            on_chunk: Callable[[int, int], None] | None = None, client=None) -> dict:
        """Run what is not done yet; ``client``: a ``distributed.Client`` to use (kept open)."""
        spec = self.spec
        resumed = self.results.prepare(spec, vehicle_theory(spec))
        done = self.results.done()
        pending = plan_chunks(spec, done)
        done_before = sum(b - a for a, b in done)
        bar = _bar(spec.trials, done_before, progress)
        t0 = time.perf_counter()
        self.gains = design_gains(spec)
        info: dict = {"executor": "in-process" if in_process else
                      (scheduler or "local-cluster")}
        try:
            if in_process:
                for a, b in pending:
                    self._finished(a, b, run_chunk_range(spec, self.gains, a, b), bar, on_chunk)
            else:
                info.update(self._run_dask(pending, scheduler, workers, bar, on_chunk, client))
        finally:
            bar.close()
        wall = time.perf_counter() - t0
        ran = sum(b - a for a, b in pending)
        summary = self.summary(wall_s=wall, ran=ran, resumed=resumed, info=info)
        self.results.write_summary(summary)
        return summary

    def _finished(self, a: int, b: int, table, bar, on_chunk) -> None:
        self.results.write_chunk(a, b, table)
        bar.update(b - a)
        if on_chunk is not None:
            on_chunk(a, b)

    def _run_dask(self, pending, scheduler, workers, bar, on_chunk, client=None) -> dict:
        from distributed import Client, LocalCluster, as_completed

        cluster = None
        own = client is None
        if client is not None:
            pass
        elif scheduler is None:
            n = workers or os.cpu_count() or 1
            cluster = LocalCluster(n_workers=n, threads_per_worker=1, processes=True,
                                   host="127.0.0.1", dashboard_address="127.0.0.1:0",
                                   silence_logs=logging.ERROR)
            client = Client(cluster)
        else:
            try:
                client = Client(scheduler, timeout="10s")
            except (OSError, TimeoutError) as exc:
                raise SpecError(f"cannot reach the Dask scheduler at {scheduler} ({exc})") from None
        futures = []
        try:
            n_workers = self._check_workers(client, scheduler)
            spec_f, gains_f = client.scatter([self.spec, self.gains], broadcast=True)
            tag = self.spec.digest()[:12]
            futures = [client.submit(run_chunk_range, spec_f, gains_f, a, b, pure=False,
                                     key=f"cvpp-campaign-{tag}-{a}-{b}") for a, b in pending]
            index = {f.key: ab for f, ab in zip(futures, pending, strict=True)}
            for fut, table in as_completed(futures, with_results=True):
                a, b = index[fut.key]
                if fut.status == "cancelled" or isinstance(table, BaseException):
                    # as_completed hands a cancelled task back as its exception: the scheduler
                    # dropped it (it lost this client, e.g. starved of CPU past its timeouts)
                    raise ClusterLost(f"the Dask scheduler dropped the task of trials {a}..{b - 1}"
                                      f" ({type(table).__name__}: it lost this client?)")
                self._finished(a, b, table, bar, on_chunk)
            return {"workers": n_workers}
        finally:
            # never let the clean-up hide what happened (a close that times out raises)
            for f in futures:
                _quietly(f.cancel)
            if own:
                _quietly(client.close, timeout=5)
            if cluster is not None:
                _quietly(cluster.close, timeout=5)  # after Ctrl-C workers may be mid-task

    def _check_workers(self, client, scheduler) -> int:
        if scheduler is not None:
            client.wait_for_workers(1, timeout=30)
        try:
            infos = client.run(_worker_info)
        except ModuleNotFoundError as exc:
            raise SpecError(f"the Dask workers cannot import cvpp_sitl ({exc}): install this "
                            "package on every worker machine") from None
        from cvpp_sitl import __version__

        bad = {w: i["cvpp_sitl"] for w, i in infos.items() if i["cvpp_sitl"] != __version__}
        if bad:
            raise SpecError(f"Dask workers run another cvpp_sitl version than {__version__}: "
                            f"{bad}")
        return len(infos)

    # -- summary -----------------------------------------------------------------------------------
    def summary(self, *, wall_s: float, ran: int, resumed: bool, info: dict) -> dict:
        import pyarrow.compute as pc

        spec = self.spec
        table = self.results.read()
        n = table.num_rows
        out = {
            "name": spec.name, "scenario": spec.scenario, "digest": spec.digest(),
            "results": str(self.results.path), "trials": spec.trials, "trials_done": n,
            "complete": n == spec.trials, "cells": spec.n_cells,
            "trials_per_cell": spec.trials_per_cell, "grid_factors": list(spec.grid_names),
            "seed": spec.seed, "resumed": resumed, "trials_this_run": ran,
            "wall_time_s": round(wall_s, 3),
            "trials_per_s": round(ran / wall_s, 3) if wall_s > 0 and ran else None,
            **info,
        }
        if "survived" in table.column_names:
            surv = table.column("survived")
            out["survival_rate"] = _rate(pc.sum(surv).as_py(), n)
            by = {}
            for p in sorted(set(table.column("prop").to_pylist())):
                sel = pc.equal(table.column("prop"), p)
                by[str(p)] = _rate(pc.sum(pc.filter(surv, sel)).as_py(), pc.sum(sel).as_py())
            out["survival_rate_by_prop"] = by
            adm = table.column("admissible")
            out["admissible_trials"] = pc.sum(adm).as_py() or 0
            out["survival_rate_admissible"] = _rate(
                pc.sum(pc.filter(surv, adm)).as_py(), out["admissible_trials"])
            out["survival_rate_inadmissible"] = _rate(
                pc.sum(pc.filter(surv, pc.invert(adm))).as_py(), n - out["admissible_trials"])
        if "crashed" in table.column_names:
            out["crashed"] = pc.sum(table.column("crashed")).as_py() or 0
        return out


class ClusterLost(RuntimeError):
    """The cluster dropped tasks mid-run; the finished chunks are saved (resume with the same
    command)."""


def _quietly(fn, *args, **kwargs) -> None:
    try:
        fn(*args, **kwargs)
    except Exception as exc:  # noqa: BLE001 - clean-up after a failure or Ctrl-C
        logging.getLogger(__name__).debug("clean-up: %s", exc)


def _rate(k, n) -> float | None:
    k = k or 0
    return None if not n else round(k / n, 6)


def _bar(total: int, initial: int, enabled: bool):
    from tqdm import tqdm

    return tqdm(total=total, initial=initial, unit="trial", desc="campaign", file=sys.stderr,
                disable=not (enabled and sys.stderr.isatty()), smoothing=0.05,
                mininterval=0.5)


def nan_to_none(obj):
    """JSON-safe copy (nan and inf become None)."""
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    if isinstance(obj, dict):
        return {k: nan_to_none(v) for k, v in obj.items()}
    if isinstance(obj, list):
        return [nan_to_none(v) for v in obj]
    return obj
