"""Where the start-up of ``cvpp-sitl run`` goes, in a fresh process: wall time of each stage,
and the process's CPU time and peak memory (less disturbed by other processes than wall time).

    .venv/bin/python scripts/profile_startup.py
    cd /tmp && PYTHONPATH=/path/to/other/checkout .venv/bin/python .../profile_startup.py

Stages, as ``cvpp-sitl run`` meets them: the interpreter and NumPy, the first kernels (the
build of the kernels loaded, or numba imported: cvpp_sitl/_kernels.py), the rest of the
imports of ``run`` (the MAVLink dialect, the stack), building the vehicle (gains from the cache,
the kernels loaded: from the build, or numba's cache), and the first step of the loop.
``bench``'s ``ready_heartbeat_s`` measures the whole from outside (process launch to the loop's
first HEARTBEAT). ``CVPP_SITL_AOT=0`` measures numba's JIT whatever is built.
"""

from __future__ import annotations

import subprocess
import sys

CHILD = r"""
import sys
import time
t0 = time.perf_counter()
import numpy
t1 = time.perf_counter()
from cvpp_sitl import _kernels
import cvpp_sitl.model.plant  # the first kernels: the build loaded, or numba imported
t2 = time.perf_counter()
from cvpp_sitl.cli import build_parser
from cvpp_sitl.cli.run import build_runtime
import cvpp_sitl.sim.runtime
t3 = time.perf_counter()
args = build_parser(only="run").parse_args(
    ["run", "--speedup", "0", "--link", "udpin:127.0.0.1:0", "--log", "none", "--quiet"])
rt = build_runtime(args)
t4 = time.perf_counter()
rt.open()
rt.step()
t5 = time.perf_counter()
rss = int(open("/proc/self/status").read().split("VmRSS:")[1].split()[0]) / 1024
import resource
use = resource.getrusage(resource.RUSAGE_SELF)
kernels = _kernels.status().split(" (")[0] + (", numba imported" if "numba" in sys.modules
                                             else ", no numba")
print(f"numpy {t1 - t0:.3f} s, kernels ({kernels}) {t2 - t1:.3f} s, "
      f"the rest of the imports {t3 - t2:.3f} s, "
      f"building the vehicle {t4 - t3:.3f} s, first loop step {t5 - t4:.3f} s; "
      f"total after the interpreter {t5 - t0:.3f} s; process CPU "
      f"{use.ru_utime + use.ru_stime:.3f} s; RSS {rss:.0f} MB, peak {use.ru_maxrss / 1024:.0f} MB")
rt.close()
"""


def main() -> int:
    for _ in range(3):
        subprocess.run([sys.executable, "-c", CHILD], check=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
