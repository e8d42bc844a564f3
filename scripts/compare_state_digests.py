"""The state topics' digests of longer seeded flights than tests/test_speed_invariants.py's, for
checking that a speed change keeps what the vehicle computes against another checkout.

    cd /tmp && PYTHONPATH=/path/to/checkout-a python /path/to/this/script.py > a.json
    cd /tmp && PYTHONPATH=/path/to/checkout-b python /path/to/this/script.py > b.json
    cmp a.json b.json

Flights (seed 7, the test's hop mission started at 1 s): 12 s in calm air, in wind with gusts
and turbulence, and in the paper's noisy state-sensor world; 14 s in calm air and in wind with
a jam of propeller 2 at 0.08 rad injected at 6 s (the detector finds and isolates it, the law
switches). Each gives the digest of every state topic and of /fdi/* (``state_digests`` of
tests/test_speed_invariants.py: every message's log time and bytes), and for the jam flights
the digest of the telemetry snapshot (every field's repr) every fifth control period. Run it
from a directory outside the checkouts so that ``PYTHONPATH`` decides which one is imported.
"""

from __future__ import annotations

import hashlib
import json
import sys
import tempfile
from pathlib import Path

TESTS = Path(__file__).resolve().parent.parent / "tests"


def main() -> int:
    sys.path.insert(0, str(TESTS))
    from test_determinism import write_mission
    from test_speed_invariants import WORLDS, state_digests

    import cvpp_sitl
    from cvpp_sitl.cli import build_parser
    from cvpp_sitl.cli.run import build_runtime
    from cvpp_sitl.model.params import FaultSpec

    d = Path(tempfile.mkdtemp())
    mission = d / "hop.plan"
    write_mission(mission)
    flights = [(world, 12.0, WORLDS[world], False) for world in ("calm", "wind", "paper")]
    flights += [("jam-calm", 14.0, [], True),
                ("jam-wind", 14.0, ["--param", "SIM_WIND_SPD=2", "--param", "SIM_GUST_STD=0.5"],
                 True)]
    out: dict = {}
    for name, sim_s, extra, jam in flights:
        log = d / f"{name}.mcap"
        args = build_parser().parse_args([
            "run", "--seed", "7", "--mission", str(mission), "--auto-start-s", "1.0",
            "--duration-s", repr(sim_s), "--param", "FS_GCS_ENABLE=0", *extra,
            "--speedup", "0", "--link", "udpin:127.0.0.1:0", "--log", str(log), "--quiet",
        ])  # fmt: skip
        rt = build_runtime(args)
        snaps = hashlib.sha256()
        injected: list = []

        def hook(rt, jam=jam, snaps=snaps, injected=injected):
            if not jam:
                return
            if not injected and rt.vehicle.now_us >= 6_000_000:
                injected.append(rt.vehicle.set_fault(FaultSpec(2, 0.08), "compare"))
            if rt._k % 5 == 0:
                s = rt.vehicle.snapshot(time_unix_us=0)
                snaps.update(repr(sorted((k, repr(v)) for k, v in s.__dict__.items())).encode())

        rt.step_hooks.append(hook)
        rt.run(install_signals=False)
        out[name] = state_digests(log)
        if jam:
            out[name]["snapshots"] = snaps.hexdigest()[:32]
    print(json.dumps(out, indent=1, sort_keys=True))
    print(f"(imported {Path(cvpp_sitl.__file__).parent})", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
