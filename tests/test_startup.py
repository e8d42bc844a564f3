"""Issue 14: what `cvpp-sitl run` imports before its boot heartbeat, and before its loop.

The first HEARTBEAT goes out while the vehicle is built; everything `run` imports before it
opens the links delays it. numba and NumPy alone are 0.7 s or more of that on this machine.
python-control (and matplotlib, scipy.signal) are for designing gains, which come from the
cache: `run` never imports them.
"""

import os
import subprocess
import sys

BOOT = """
import sys
from cvpp_sitl.autopilot.paramstore import check_speedup
from cvpp_sitl.logs.tlog import tlog_path_for
from cvpp_sitl.sim.boot import BootHeartbeat, boot_sysid
from cvpp_sitl.sim.transport import Transport
check_speedup(1.0)
assert boot_sysid(None, None) == 1
heavy = sorted(m for m in ("numba", "numpy", "scipy", "control") if m in sys.modules)
print(",".join(heavy))
"""

RUN = """
import sys
from cvpp_sitl.cli import build_parser
from cvpp_sitl.cli.run import build_runtime
args = build_parser(only="run").parse_args(
    ["run", "--speedup", "0", "--link", "udpin:127.0.0.1:0", "--log", "none", "--quiet"])
rt = build_runtime(args)
rt.open()
rt.step()
rt.close()
print(",".join(sorted(m for m in ("control", "matplotlib", "scipy.signal") if m in sys.modules)))
"""


def _imports(code: str, env: dict | None = None) -> str:
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         timeout=300, env=env)
    assert out.returncode == 0, out.stderr
    return out.stdout.strip()


def test_the_boot_heartbeat_needs_no_numerical_stack():
    assert _imports(BOOT) == ""


def test_run_imports_no_design_tools(tmp_path):
    env = {**os.environ, "CVPP_SITL_CACHE_DIR": str(tmp_path)}
    _imports(RUN, env)  # an empty cache: this run designs the gains (python-control) and keeps them
    assert list(tmp_path.glob("gains-*.npz"))
    assert _imports(RUN, env) == ""  # the next one loads them
