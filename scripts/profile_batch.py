"""Time the Monte Carlo's closed loop (bench's batch_closed_loop_vehicle_s_per_s), best of N.

    .venv/bin/python scripts/profile_batch.py [--trials 1000] [--loop fused|python]
        [--threads 1] [--repeats 3] [--knowledge detect] [--settle-s 5] [--parts]

Prints vehicle-seconds per second on wall time and on the process's CPU time
(``time.process_time``: all threads' CPU, so on 2 threads it is the work, not the latency),
and the wall time inside the fused loop's compiled call (``fused_kernel_wall_us_per_vehicle_s``),
best of ``--repeats`` runs each, set-up (draws, gains, objects) not counted; the kernels are
loaded before the timing. ``--parts``: the CPU time of each kernel the fused loop calls, one
thread, each on all N vehicles for 250 updates (one simulated second; the plant's 4 steps per
update in structure of arrays), from the vehicles' state after 1 s of the default trials, in
µs per vehicle-second: where the loop's time goes. (This VM has no hardware counters for
``perf stat``; the figures are CPU time, best of ``--repeats``, and other processes on the
cores inflated them by up to ~30 % here.)
"""

from __future__ import annotations

import argparse
import json
import math
import os
import time


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--trials", type=int, default=1000)
    ap.add_argument("--loop", choices=("fused", "python"), default="fused")
    ap.add_argument("--threads", type=int, default=0, help="0: the loop's default")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--knowledge", choices=("detect", "oracle"), default="detect")
    ap.add_argument("--settle-s", type=float, default=5.0,
                    help="simulated seconds per trial (bench: 5)")
    ap.add_argument("--parts", action="store_true", help="time each kernel of the loop alone")
    args = ap.parse_args()
    if args.threads:
        os.environ["CVPP_SITL_THREADS"] = str(args.threads)
    from cvpp_sitl.apps import montecarlo as mc
    from cvpp_sitl.control.synthesis import default_gains
    from cvpp_sitl.model.params import VehicleParams

    gains = default_gains(VehicleParams())
    if args.parts:
        return parts(args.trials, gains, args.repeats)
    mc.run(mc.MonteCarloOptions(trials=2, criterion=mc.SuccessCriterion(settle_s=2.0)),
           gains=gains, knowledge=args.knowledge, loop=args.loop)  # kernels loaded
    kernel = _time_the_fused_kernel()
    walls, cpus, kernels = [], [], []
    for _ in range(args.repeats):
        kernel["wall_s"] = 0.0
        c0 = time.process_time()
        r = mc.run(mc.MonteCarloOptions(
            trials=args.trials, criterion=mc.SuccessCriterion(settle_s=args.settle_s)),
                   gains=gains,
                   knowledge=args.knowledge, loop=args.loop)
        cpu = time.process_time() - c0
        walls.append(r.wall_time_s)
        cpus.append(cpu - r.setup_wall_time_s)  # (set-up is single-threaded: wall ≈ CPU)
        kernels.append(kernel["wall_s"])
    vs = args.trials * r.sim_time_s
    print(json.dumps({
        "trials": args.trials, "loop": args.loop, "knowledge": args.knowledge,
        "threads": args.threads or "default", "repeats": args.repeats,
        "wall_vehicle_s_per_s": round(vs / min(walls)),
        "cpu_vehicle_s_per_s": round(vs / min(cpus)),
        "wall_us_per_vehicle_s": round(min(walls) / vs * 1e6, 1),
        "cpu_us_per_vehicle_s": round(min(cpus) / vs * 1e6, 1),
        "fused_kernel_wall_us_per_vehicle_s": (round(min(kernels) / vs * 1e6, 1)
                                               if args.loop == "fused" else None),
        "load": os.getloadavg()[0],
    }))


def _time_the_fused_kernel() -> dict:
    """Wrap the fused loop's kernel so that its calls' wall time adds up in the returned dict
    (``wall_s``): what the loop spends inside its one compiled call, against the whole loop
    (the first period in Python, the first blocks of normals, the glue between chunks)."""
    from cvpp_sitl.autopilot import batch_loop

    kernel = batch_loop.closed_loop_kernel
    spent = {"wall_s": 0.0}

    def timed(*args):
        t0 = time.perf_counter()
        kernel(*args)
        spent["wall_s"] += time.perf_counter() - t0

    batch_loop.closed_loop_kernel = timed
    return spent


def parts(n: int, gains, repeats: int) -> None:
    """Each kernel of the fused loop alone (see the module docstring)."""
    import numba
    import numpy as np

    from cvpp_sitl._kernels import KERNELS, jit_of
    from cvpp_sitl.apps import montecarlo as mc
    from cvpp_sitl.control import controller as co
    from cvpp_sitl.control import estimator as es
    from cvpp_sitl.control import fdi as fd
    from cvpp_sitl.model import plant as pl
    from cvpp_sitl.model import sensors as se

    numba.set_num_threads(1)
    got = {}
    init = mc.fused_batch.FusedBatchLoop.__init__

    def grab(self, plant, sensors, est, ctl, **kw):  # the loop's objects, after the run
        got.update(plant=plant, sensors=sensors, est=est, ctl=ctl, **kw)
        init(self, plant, sensors, est, ctl, **kw)

    mc.fused_batch.FusedBatchLoop.__init__ = grab
    mc.run(mc.MonteCarloOptions(trials=n, criterion=mc.SuccessCriterion(settle_s=1.0)),
           gains=gains, knowledge="detect", loop="fused")
    mc.fused_batch.FusedBatchLoop.__init__ = init
    P, S, E, C = got["plant"], got["sensors"], got["est"], got["ctl"]
    F, A = got["fdi"], got["act_sensors"]
    updates = 250
    out = {}

    def timed(name, fn):
        best = math.inf
        for _ in range(repeats):
            c0 = time.process_time()
            for _ in range(updates):
                fn()
            best = min(best, time.process_time() - c0)
        out[name] = round(best / n * 1e6 * 250 / updates, 1)

    rng = np.random.default_rng(0)
    z, za = rng.standard_normal((n, 12)), rng.standard_normal((n, 5))
    kt, ka = E._gains_translation[-1], E._gains_rotation[-1]
    gyro, vz = S.meas[:, 10:13], S.meas[:, 5]
    pos, yaw, armed = np.zeros((n, 3)), np.full(n, np.nan), np.ones(n, dtype=np.bool_)
    ctl_args = (E.est, pos, pos, yaw, armed, C._no_hold, C._ref_mode, C._lean_ref,
                C._thrust_ref, C.state, C._cfg, gains.k_healthy, gains.k_fault, C._alloc,
                C._stuck, C._c, C._w0_target, C._w0_trim, 0.004, C.out, C._x)
    lanes = pl.LANES
    nb = n // lanes
    sa = np.empty((nb, pl.NX * lanes))
    uu = np.empty((nb, pl.NU * lanes))
    pp = np.empty((nb, pl.NP * lanes))
    dec = np.empty((nb, lanes))
    for b in range(nb):
        rows = slice(b * lanes, (b + 1) * lanes)
        sa[b] = P.states[rows].T.ravel()
        uu[b] = P.inputs[rows].T.ravel()
        pp[b] = P.params[rows].T.ravel()
        pl.lane_decay(pp[b], 0.001, dec[b])
    sb = np.empty_like(sa)

    # numba's own dispatcher of the lane kernel: a kernel the build serves (a guard) cannot be
    # called from this function's JIT
    step_lanes = jit_of(KERNELS["cvpp_sitl.model.plant.step_lanes_kernel"])

    @numba.njit
    def plant_period(sa, sb, uu, pp, dec):
        for b in range(sa.shape[0]):
            for _ in range(2):
                step_lanes(sa[b], uu[b], pp[b], dec[b], 0.001, sb[b])
                step_lanes(sb[b], uu[b], pp[b], dec[b], 0.001, sa[b])

    plant_period(sa, sb, uu, pp, dec)
    normals = np.empty((n, 17))
    timed("noise draws (numpy, 12 + 5 per update)", lambda: rng.standard_normal(out=normals))
    timed("state sensors", lambda: se.measure_kernel(P.states, z, S._sigma, S.meas))
    timed("actuator sensors", lambda: se.actuator_kernel(P.states, za, A._k, A._sig, False,
                                                          A.meas))
    timed("estimator", lambda: es.filter_kernel(S.meas, E._fs, E._cmd, E._p, kt, ka, E._stuck,
                                                E._c, 0.004, E.est, E.euler))
    timed("fault detector", lambda: fd.fdi_kernel(gyro, vz, E.est, A.meas, F._cmd, F.state,
                                                  F.out, F._params, 2_000_000, 0.004))
    timed("controller", lambda: co.control_kernel(*ctl_args))
    timed("plant, 4 steps (structure of arrays)", lambda: plant_period(sa, sb, uu, pp, dec))
    out["sum"] = round(sum(out.values()), 1)
    # the Python loop's plant for comparison: BatchPlant's prange kernel, the scalar step per
    # vehicle on its rows
    s0, s1 = P.states.copy(), np.empty_like(P.states)
    work = np.empty((n, pl.NWORK))

    def scalar_period():
        for _ in range(2):
            pl.step_batch_parallel_kernel(s0, P.inputs, P.params, 0.001, s1, work)
            pl.step_batch_parallel_kernel(s1, P.inputs, P.params, 0.001, s0, work)

    timed("(the Python loop's plant, 4 scalar steps: not in the sum)", scalar_period)
    print(json.dumps({"trials": n, "us_per_vehicle_s_one_thread": out,
                      "load": os.getloadavg()[0]}, ensure_ascii=False))


if __name__ == "__main__":
    main()
