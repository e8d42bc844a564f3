"""Issue 14: the kernels built ahead of time (cvpp_sitl/_kernels.py, cvpp_sitl/apps/kernels.py).

What a build serves must be what numba's JIT computes (tests/test_speed_invariants.py flies
both); here: the type guard hands every call it was not built for to the JIT, a build is keyed
by the sources so a change never serves stale code, a failed build falls back to the JIT with
one line, and ``run`` without a build starts one in the background.
"""

import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np

from cvpp_sitl import _codecache, _kernels
from cvpp_sitl.apps import kernels as builder


def _guard_module(where: Path):
    import pickle

    manifest = pickle.loads((where / "manifest.pickle").read_bytes())
    return _kernels._load_extension(_kernels.GUARD_NAME, where / manifest["guard_file"])


def test_the_guard_calls_the_build_only_with_the_types_it_was_built_for(kernels_built):
    guard = _guard_module(kernels_built)
    specs = [("a", np.dtype(np.float64), 1, "C", True), ("f",), ("i",), ("b",)]
    g = guard.Guard("k", lambda *a, **kw: "jit", [(lambda *a: "built", specs)])
    x = np.zeros(4)
    assert g(x, 1.0, 2, True) == "built"
    assert g(x, np.float64(1.0), np.int64(2), np.bool_(True)) == "built"  # numba types these so
    readonly = np.zeros(4)
    readonly.flags.writeable = False
    for args in (
        (np.zeros(4, dtype=np.int64), 1.0, 2, True),  # another dtype of the same size
        (np.zeros((4, 1)), 1.0, 2, True),  # another number of dimensions
        (np.zeros(8)[::2], 1.0, 2, True),  # a strided view ('A' layout)
        (readonly, 1.0, 2, True),
        ([0.0] * 4, 1.0, 2, True),  # not an array
        (x, 1, 2, True),  # an int for a float: numba would compile an int64 version
        (x, 1.0, 2.0, True),
        (x, 1.0, True, True),  # a bool is not an int64 to numba
        (x, 1.0, 2**70, True),  # beyond int64
        (x, 1.0, 2, 1),
        (x, 1.0, 2),  # too few
    ):
        assert g(*args) == "jit", args
    assert g(x, 1.0, 2, b=True) == "jit"  # keywords: numba's dispatcher
    assert g.compiled == 1 and "k" in repr(g) and g.py_func is None
    # the Python function, positional or by keyword (review of 9874170: the keyword was ignored)
    for made in (guard.Guard("k", len, [], len), guard.Guard("k", len, [], py_func=len)):
        assert made.py_func is len


def test_a_build_is_keyed_by_every_source_of_the_kernel_layers(tmp_path, monkeypatch):
    pkg = tmp_path / "cvpp_sitl"
    for layer in _kernels.KERNEL_LAYERS + ("apps",):
        shutil.copytree(_kernels.PACKAGE / layer, pkg / layer,
                        ignore=shutil.ignore_patterns("__pycache__"))
    for f in ("_kernels.py", "_kernel_guard.c"):
        shutil.copy(_kernels.PACKAGE / f, pkg / f)
    monkeypatch.setattr(_kernels, "PACKAGE", pkg)
    monkeypatch.setattr(_kernels, "GUARD_SOURCE", pkg / "_kernel_guard.c")
    key = _kernels.build_key()
    assert _kernels.build_key() == key
    for changed in ("model/plant.py", "control/estimator.py", "autopilot/commander.py",
                    "_kernel_guard.c", "apps/kernels.py"):
        f = pkg / changed
        text = f.read_bytes()
        f.write_bytes(text + b"\n# a change\n")
        assert _kernels.build_key() != key, changed  # a kernel, a constant a kernel reads, ...
        f.write_bytes(text)
    (pkg / "model" / "new_kernels.py").write_text("X = 1\n")  # a new kernel module
    assert _kernels.build_key() != key


def test_only_kernels_of_the_keyed_layers_with_pycc_options_may_be_served():
    def k(module, **options):
        def f():
            pass
        f.__module__ = module
        return _kernels.Kernel(f, options)

    assert _kernels.servable(k("cvpp_sitl.model.plant", cache=True))
    assert _kernels.servable(k("cvpp_sitl.autopilot.vehicle", cache=True, fastmath=False))
    assert not _kernels.servable(k("cvpp_sitl.model.plant", cache=True, parallel=True))
    assert not _kernels.servable(k("cvpp_sitl.model.plant", fastmath=True))
    assert not _kernels.servable(k("cvpp_sitl.apps.montecarlo", cache=True))  # not in the key
    assert not _kernels.servable(k("cvpp_sitl._kernels"))
    assert not _kernels.servable(k("other.model.plant"))


def test_the_served_kernels_say_where_they_come_from():
    from cvpp_sitl.model import plant

    assert plant.step_kernel is _kernels.KERNELS["cvpp_sitl.model.plant.step_kernel"].served
    if _kernels.status().startswith("built ahead of time"):
        # the prange kernel stays JIT-only: no compiled signature, every call to the JIT
        k = _kernels.KERNELS["cvpp_sitl.model.plant.step_batch_parallel_kernel"]
        assert k.served.compiled == 0
    else:
        assert type(plant.step_kernel).__name__ == "CPUDispatcher"  # numba's, as before



#: a child process (the build in the cache directory serving) importing every kernel module:
#: does each served kernel give its Python function, as numba's dispatcher does, and can the
#: onboard-isolation check of the fused loop read its source?
PY_FUNC_CHILD = """
import inspect, json
from cvpp_sitl import _kernels
from cvpp_sitl.autopilot import batch_loop, vehicle
from cvpp_sitl.control import controller, estimator, fdi
out = {"status": _kernels.status(),
       "wrong": [n for n, k in _kernels.KERNELS.items() if k.served.py_func is not k.py_func],
       "source": "closed_loop_kernel" in inspect.getsource(batch_loop.closed_loop_kernel.py_func)}
print(json.dumps(out))
"""


def test_a_served_kernel_gives_its_python_function_as_numba_does(kernels_built):
    """Regression (CI, stop 17): with a build in the cache directory at import, the guard had
    no ``py_func`` and the fused loop's onboard-isolation test failed on an AttributeError
    (tests/test_batch_loop.py reads the kernel's source through it)."""
    import json

    env = {**os.environ, "CVPP_SITL_CACHE_DIR": str(kernels_built.parent)}
    env.pop("CVPP_SITL_AOT", None)
    out = subprocess.run([sys.executable, "-c", PY_FUNC_CHILD], capture_output=True, text=True,
                         env=env, timeout=300)
    assert out.returncode == 0, out.stderr
    got = json.loads(out.stdout.strip().splitlines()[-1])
    assert got["status"].startswith("built ahead of time"), got["status"]
    assert got["wrong"] == [] and got["source"]


def test_the_batch_profile_times_its_parts_where_a_build_serves(kernels_built):
    """Regression: ``scripts/profile_batch.py --parts`` (docs/performance.md's parts table)
    called the plant's lane kernel from a function of its own JIT, which cannot type the
    build's guard: with a build in the cache directory it failed before timing anything."""
    import json

    root = Path(__file__).resolve().parents[1]  # the script and the package of this tree
    env = {**os.environ, "CVPP_SITL_CACHE_DIR": str(kernels_built.parent),
           "PYTHONPATH": os.pathsep.join([str(root), os.environ.get("PYTHONPATH", "")])}
    env.pop("CVPP_SITL_AOT", None)
    script = root / "scripts" / "profile_batch.py"
    out = subprocess.run([sys.executable, str(script), "--parts", "--trials", "32",
                          "--repeats", "1"], capture_output=True, text=True, env=env,
                         timeout=600)
    assert out.returncode == 0, out.stderr[-2000:]
    parts = json.loads(out.stdout.strip().splitlines()[-1])["us_per_vehicle_s_one_thread"]
    assert all(v > 0 for v in parts.values()) and len(parts) == 9, parts


RUN = ["run", "--speedup", "0", "--duration-s", "0.3", "--link", "udpin:127.0.0.1:0",
       "--log", "none", "--quiet", "--params", "none"]


def _isolated_cache(tmp_path) -> dict:
    """An empty cache directory but for the gains (a run need not design them)."""
    for gains in _codecache.cache_dir().glob("gains-*.npz"):
        shutil.copy(gains, tmp_path)
    env = {**os.environ, "CVPP_SITL_CACHE_DIR": str(tmp_path)}
    env.pop("CVPP_SITL_AOT_BUILD", None)  # as a user's run: builds if it can
    env.pop("CVPP_SITL_AOT", None)
    return env


def test_a_failed_build_falls_back_to_the_jit_with_one_line(tmp_path):
    env = {**_isolated_cache(tmp_path), "CC": str(tmp_path / "no-such-cc")}
    cli = [sys.executable, "-m", "cvpp_sitl"]
    built = subprocess.run([*cli, "kernels", "--build"], capture_output=True, text=True,
                           env=env, timeout=300)
    assert built.returncode == 1
    failed = [line for line in built.stdout.splitlines() if "failed" in line]
    assert len(failed) == 1 and "no C compiler" in failed[0], built.stdout
    assert not list(tmp_path.glob("kernels-*/manifest.pickle"))
    run = subprocess.run([*cli, *RUN], capture_output=True, text=True, env=env, timeout=300)
    assert run.returncode == 0, run.stderr
    lines = [line for line in run.stdout.splitlines() if "kernels" in line]
    assert len(lines) == 1 and "numba's JIT (the ahead-of-time build failed" in lines[0], lines
    assert "no C compiler" in lines[0]
    status = subprocess.run([*cli, "kernels"], capture_output=True, text=True, env=env)
    assert "numba's JIT (the ahead-of-time build failed" in status.stdout


def test_run_without_a_build_starts_one_in_the_background(tmp_path, monkeypatch):
    monkeypatch.setenv("CVPP_SITL_CACHE_DIR", str(tmp_path))
    monkeypatch.delenv("CVPP_SITL_AOT", raising=False)
    started = []
    monkeypatch.setattr(builder.subprocess, "Popen", lambda cmd, **kw: started.append((cmd, kw)))
    monkeypatch.setenv("CVPP_SITL_AOT_BUILD", "0")  # the tests' setting: nothing starts
    assert builder.after_launch() is None and not started
    monkeypatch.setenv("CVPP_SITL_AOT_BUILD", "1")
    line = builder.after_launch()
    assert "in the background" in line
    (cmd, kw), = started
    assert cmd[:3] == ["nice", "-n", "19"] and cmd[-2:] == ["--child", "--background"]
    assert kw["env"]["CVPP_SITL_AOT"] == "0" and kw["start_new_session"]
    monkeypatch.setenv("CVPP_SITL_AOT", "0")  # JIT asked for: no build either
    assert builder.after_launch() is None and len(started) == 1


def test_kernels_says_which_serves(tmp_path):
    out = subprocess.run([sys.executable, "-m", "cvpp_sitl", "kernels"], capture_output=True,
                         text=True, env=_isolated_cache(tmp_path), timeout=120)
    assert out.returncode == 0
    assert out.stdout.startswith("kernels: numba's JIT (no build for these sources yet")
