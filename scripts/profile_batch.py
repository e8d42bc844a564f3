"""Time the Monte Carlo's closed loop (bench's batch_closed_loop_vehicle_s_per_s), best of N.

    .venv/bin/python scripts/profile_batch.py [--trials 1000] [--loop fused|python]
        [--threads 1] [--repeats 3] [--knowledge detect]

Prints vehicle-seconds per second on wall time and on the process's CPU time
(``time.process_time``: all threads' CPU, so on 2 threads it is the work, not the latency),
best of ``--repeats`` runs each, set-up (draws, gains, objects) not counted; the kernels are
loaded before the timing. Instructions, which load does not change: the difference of two
``perf stat -e instructions:u`` counts of ``--repeats 1`` runs with ``--settle-s 5`` and
``--settle-s 1``, over 4,000 vehicle-seconds (N = 1,000), is the loop's count per
vehicle-second (the set-up, the imports and the summary cancel).
"""

from __future__ import annotations

import argparse
import json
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
    args = ap.parse_args()
    if args.threads:
        os.environ["CVPP_SITL_THREADS"] = str(args.threads)
    from cvpp_sitl.apps import montecarlo as mc
    from cvpp_sitl.control.synthesis import default_gains
    from cvpp_sitl.model.params import VehicleParams

    gains = default_gains(VehicleParams())
    mc.run(mc.MonteCarloOptions(trials=2, criterion=mc.SuccessCriterion(settle_s=2.0)),
           gains=gains, knowledge=args.knowledge, loop=args.loop)  # kernels loaded
    walls, cpus = [], []
    for _ in range(args.repeats):
        c0 = time.process_time()
        r = mc.run(mc.MonteCarloOptions(
            trials=args.trials, criterion=mc.SuccessCriterion(settle_s=args.settle_s)),
                   gains=gains,
                   knowledge=args.knowledge, loop=args.loop)
        cpu = time.process_time() - c0
        walls.append(r.wall_time_s)
        cpus.append(cpu - r.setup_wall_time_s)  # (set-up is single-threaded: wall ≈ CPU)
    vs = args.trials * r.sim_time_s
    print(json.dumps({
        "trials": args.trials, "loop": args.loop, "knowledge": args.knowledge,
        "threads": args.threads or "default", "repeats": args.repeats,
        "wall_vehicle_s_per_s": round(vs / min(walls)),
        "cpu_vehicle_s_per_s": round(vs / min(cpus)),
        "wall_us_per_vehicle_s": round(min(walls) / vs * 1e6, 1),
        "cpu_us_per_vehicle_s": round(min(cpus) / vs * 1e6, 1),
        "load": os.getloadavg()[0],
    }))


if __name__ == "__main__":
    main()
