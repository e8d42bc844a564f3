"""Issue 14: what `cvpp-sitl run` imports before its boot heartbeat, and before its loop.

The first HEARTBEAT goes out while the vehicle is built; everything `run` imports before it
opens the links delays it. numba and NumPy alone are 0.7 s or more of that on this machine.
python-control (and matplotlib, scipy.signal) are for designing gains, which come from the
cache: `run` never imports them. Nor pymavlink's common dialect (the autopilot holds its own
MAVLink numbers, the link has the generated dialect).
"""

import os
import subprocess
import sys
from pathlib import Path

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
print(",".join(sorted(m for m in ("control", "matplotlib", "scipy.signal",
                                   "pymavlink.dialects.v20.common") if m in sys.modules)))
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


FLIGHT = """
import sys
from cvpp_sitl import _kernels
from cvpp_sitl.cli import main
rc = main(["run", "--speedup", "0", "--duration-s", "4", "--link", "udpin:127.0.0.1:0",
           "--log", sys.argv[1], "--quiet", "--params", "none", "--mission", sys.argv[2],
           "--auto-start-s", "0.5"])
print(rc, _kernels.status().split(" (")[0], ",".join(
    sorted(m for m in ("numba", "scipy", "llvmlite") if m in sys.modules)), sep="|")
"""


def test_run_on_the_built_kernels_imports_neither_numba_nor_scipy(tmp_path, kernels_built):
    """Issue 14's 150 MB and 1 s: numba (90 MB, ~0.5 s with its first kernel) and SciPy's
    linear algebra are not in a `run` that takes off and flies, logging, on the build."""
    mission = Path(__file__).resolve().parents[1] / "missions" / "square.plan"
    env = {**os.environ, "CVPP_SITL_AOT": "1"}
    out = subprocess.run([sys.executable, "-c", FLIGHT, str(tmp_path / "f.mcap"), str(mission)],
                         capture_output=True, text=True, timeout=300, env=env)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip().splitlines()[-1] == "0|built ahead of time|"


DIALECT = """
import builtins, sys
compiled = []
_compile = builtins.compile
def counting_compile(source, filename, *args, **kwargs):
    if str(filename).endswith("_mavlink_cvpp.py"):
        compiled.append(filename)
    return _compile(source, filename, *args, **kwargs)
builtins.compile = counting_compile
from cvpp_sitl.link.dialect import mavlink
m = mavlink.MAVLink_heartbeat_message(2, 3, 0, 0, 4, 3)
print(len(compiled), mavlink.__name__, mavlink.__file__.endswith("_mavlink_cvpp.py"),
      sys.modules["cvpp_sitl.link"]._mavlink_cvpp is mavlink, m.get_type())
"""


def test_the_dialect_is_compiled_at_most_once_where_python_writes_no_bytecode(tmp_path):
    """Issue 14: with PYTHONDONTWRITEBYTECODE (or a __pycache__ older than the source) every run
    compiled the package anew, the 25,000-line dialect alone 0.35 s and ~65 MB of resident
    memory. Now the first run at most compiles it (and keeps its code in the cache directory),
    the next ones do not."""
    env = {**os.environ, "CVPP_SITL_CACHE_DIR": str(tmp_path), "PYTHONDONTWRITEBYTECODE": "1"}
    ok = "cvpp_sitl.link._mavlink_cvpp True True HEARTBEAT"
    assert _imports(DIALECT, env)[1:] == f" {ok}"
    assert _imports(DIALECT, env) == f"0 {ok}"


def test_the_code_cache_keeps_the_code_and_compiles_a_changed_or_damaged_one(tmp_path,
                                                                             monkeypatch):
    import builtins

    from cvpp_sitl import _codecache

    cache, src = tmp_path / "cache", tmp_path / "src"
    (src / "ccprobe").mkdir(parents=True)
    (src / "ccprobe" / "__init__.py").write_text("")
    module = src / "ccprobe" / "gen.py"
    module.write_text("VALUE = 1\n")
    monkeypatch.setenv("CVPP_SITL_CACHE_DIR", str(cache))
    monkeypatch.setattr(sys, "dont_write_bytecode", True)
    monkeypatch.syspath_prepend(str(src))
    finder = _codecache.install("ccprobe")
    assert isinstance(finder, _codecache.CachedCodeFinder)
    compiled = []
    real_compile = builtins.compile

    def counting(source, filename, *args, **kwargs):
        if str(filename).endswith("gen.py"):
            compiled.append(filename)
        return real_compile(source, filename, *args, **kwargs)

    monkeypatch.setattr(builtins, "compile", counting)

    def load():
        import importlib

        sys.modules.pop("ccprobe.gen", None)
        m = importlib.import_module("ccprobe.gen")
        assert isinstance(m.__loader__, _codecache.CachedCodeLoader)
        assert sys.modules["ccprobe"].gen is m and m.__file__ == str(module)
        return m.VALUE

    try:
        assert (load(), len(compiled)) == (1, 1)
        assert (load(), len(compiled)) == (1, 1)  # from the cache
        (file,) = cache.glob("code-ccprobe.gen-*.marshal")
        file.write_bytes(file.read_bytes()[:5])  # truncated: compiled again
        assert (load(), len(compiled)) == (1, 2)
        assert (load(), len(compiled)) == (1, 2)
        module.write_text("VALUE = 22\n")  # a changed source: compiled again, the old file gone
        assert (load(), len(compiled)) == (22, 3)
        assert (load(), len(compiled)) == (22, 3)
        assert len(list(cache.glob("code-ccprobe.gen-*.marshal"))) == 1
        other = tmp_path / "other"  # a second checkout of the same package keeps its own file
        (other / "ccprobe").mkdir(parents=True)
        (other / "ccprobe" / "__init__.py").write_text("")
        (other / "ccprobe" / "gen.py").write_text("VALUE = 3\n")
        sys.path.insert(0, str(other))
        sys.modules.pop("ccprobe", None)
        module = other / "ccprobe" / "gen.py"
        assert (load(), len(compiled)) == (3, 4)
        assert len(list(cache.glob("code-ccprobe.gen-*.marshal"))) == 2
        sys.path.remove(str(other))
    finally:
        sys.meta_path.remove(finder)
        sys.modules.pop("ccprobe.gen", None)
        sys.modules.pop("ccprobe", None)
    monkeypatch.setattr(sys, "dont_write_bytecode", False)
    assert _codecache.install("ccprobe") is None  # Python's own cache serves


def test_the_code_cache_directory_is_the_gains_one(tmp_path, monkeypatch):
    from cvpp_sitl import _codecache as codecache
    from cvpp_sitl.control import gain_cache

    for env in ({"CVPP_SITL_CACHE_DIR": str(tmp_path)}, {"XDG_CACHE_HOME": str(tmp_path)}, {}):
        monkeypatch.delenv("CVPP_SITL_CACHE_DIR", raising=False)
        monkeypatch.delenv("XDG_CACHE_HOME", raising=False)
        for k, v in env.items():
            monkeypatch.setenv(k, v)
        assert codecache.cache_dir() == gain_cache.cache_dir()


def test_the_code_cache_steps_aside_without_a_cache_directory(tmp_path, monkeypatch):
    import importlib

    from cvpp_sitl import _codecache

    (tmp_path / "ccprobe3").mkdir()
    (tmp_path / "ccprobe3" / "__init__.py").write_text("")
    (tmp_path / "ccprobe3" / "gen.py").write_text("VALUE = 7\n")
    monkeypatch.setattr(sys, "dont_write_bytecode", True)
    monkeypatch.syspath_prepend(str(tmp_path))

    def no_home():
        raise RuntimeError("Could not determine home directory.")

    monkeypatch.setattr(_codecache, "cache_dir", no_home)
    finder = _codecache.install("ccprobe3")
    try:
        assert importlib.import_module("ccprobe3.gen").VALUE == 7  # compiled as Python would
    finally:
        sys.meta_path.remove(finder)
        sys.modules.pop("ccprobe3.gen", None)
        sys.modules.pop("ccprobe3", None)
