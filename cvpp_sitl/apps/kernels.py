"""The kernels built ahead of time (issue 14): when, how, and the one line when it fails.

``cvpp_sitl/_kernels.py`` serves a build when one matches the sources; this module makes it.

How: a child process (``cvpp-sitl kernels --child``, with ``CVPP_SITL_AOT=0`` so that every
kernel is numba's JIT) flies short seeded ``run`` flights (cli/kernels.py) in each world the
vehicle knows (calm air with the avionics and the EKF, wind with gusts and turbulence, the paper's
noisy full-state sensors, a jammed servo the detector isolates), so numba compiles each kernel
for the argument types the loop really passes; those signatures are compiled once more by
numba.pycc (the same code generator, into one extension module), a small C type guard
(``_kernel_guard.c``) is compiled with the system's C compiler, and both land, with a manifest
of the signatures, in ``kernels-<key>/`` of the cache directory (atomically: a directory
appears complete or not at all). Parallel (prange) kernels and kernels no flight called stay
numba's JIT. A build takes ~25 s of CPU (45-105 s of wall time on this project's 2 shared
cores).

When, for each kind of user:

- ``cvpp-sitl run`` on a machine without a matching build flies at once on numba's JIT, as
  before, and starts the build in the background (``nice``, detached, one at a time: a lock),
  saying so in one line; the next ``run`` starts on the build. Building in the foreground would
  delay the first flight by the build's half minute, and a build at install time is not
  possible with an editable install (no install hook runs code). If the build fails (no C
  compiler, say), each ``run`` says so in one line and flies on the JIT; the failure is kept
  per source version (a marker file), so ``run`` does not retry until the sources change or
  ``cvpp-sitl kernels --build`` is asked to.
- ``cvpp-sitl bench`` builds first, in the foreground, when no build matches (its judged
  figures are those of the built steady state, and it says which it measured).
- CI and the tests: ``CVPP_SITL_AOT_BUILD=0`` (tests/conftest.py sets it) starts no background
  builds; the tests that need the build make it once per session (and reuse a matching one).
- ``CVPP_SITL_AOT=0`` serves numba's JIT whatever is built; ``cvpp-sitl kernels`` says which
  serves, ``cvpp-sitl kernels --build`` builds now.
"""

from __future__ import annotations

import os
import pickle
import shlex
import shutil
import subprocess
import sys
import sysconfig
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

from cvpp_sitl import _kernels
from cvpp_sitl._codecache import cache_dir

#: builds of other source versions kept in the cache directory
KEEP_BUILDS = 4


def built() -> Path | None:
    """The build matching the current sources, or None."""
    try:
        where = _kernels.build_dir()
    except (OSError, RuntimeError):
        return None
    return where if (where / "manifest.pickle").is_file() else None


def failure() -> str | None:
    """Why the last build of the current sources failed, or None."""
    try:
        return _failed_marker(_kernels.build_key()).read_text().strip() or "unknown"
    except (OSError, RuntimeError):
        return None


def _failed_marker(key: str) -> Path:
    return cache_dir() / f"kernels-{key[:32]}.failed"


#: the build's child process (the CLI, which flies the warm-up as ``run`` builds its vehicle)
_CHILD = [sys.executable, "-m", "cvpp_sitl", "kernels", "--child"]


def _child_env() -> dict:
    return {**os.environ, "CVPP_SITL_AOT": "0", "CVPP_SITL_AOT_BUILD": "0"}


def ensure_built(say=print) -> Path | None:
    """Build now (in a child process) unless a build matches; the build, or None (and one
    line through ``say``) if it failed."""
    where = built()
    if where is not None:
        return where
    t0 = time.monotonic()
    say("kernels: compiling them ahead of time (once per source version; ~25 s of CPU) ...")
    proc = subprocess.run(_CHILD, env=_child_env(), capture_output=True, text=True)
    where = built()
    if where is None:
        reason = failure() or (proc.stderr.strip().splitlines() or ["no output"])[-1]
        say(f"kernels: the ahead-of-time build failed ({reason}); numba's JIT serves")
    else:
        say(f"kernels: built in {time.monotonic() - t0:.0f} s ({where})")
    return where


def after_launch() -> str | None:
    """For ``cvpp-sitl run`` once its loop is up: a line to show, if any. Without a matching
    build, starts one in the background (unless ``CVPP_SITL_AOT_BUILD=0`` or ``AOT=0``, or the
    last build of these sources failed: then that is the line)."""
    if os.environ.get("CVPP_SITL_AOT", "1") == "0" or built() is not None:
        return None
    why = failure()
    if why is not None:
        return (f"  kernels: numba's JIT (the ahead-of-time build failed: {why}; "
                f"`cvpp-sitl kernels --build` retries)")
    if os.environ.get("CVPP_SITL_AOT_BUILD", "1") == "0":
        return None
    try:
        log = cache_dir() / "kernels-build.log"
        log.parent.mkdir(parents=True, exist_ok=True)
        with open(log, "ab") as out:
            subprocess.Popen(["nice", "-n", "19", *_CHILD, "--background"], env=_child_env(),
                             stdin=subprocess.DEVNULL, stdout=out, stderr=out,
                             start_new_session=True)
    except (OSError, RuntimeError) as err:
        return f"  kernels: numba's JIT (cannot start the ahead-of-time build: {err})"
    return (f"  kernels: numba's JIT this time; compiling them ahead of time in the background "
            f"for the next runs (log: {log})")


def build_here(warm_up: Callable[[], None], background: bool = False) -> int:
    """The child's work: build the kernels of the current sources after ``warm_up()`` (flights
    that make numba compile each kernel); ``background``: give way to a build already running
    instead of waiting for it. Exit status 0 built (or nothing to do), 1 failed, 2 misused."""
    if os.environ.get("CVPP_SITL_AOT") != "0":
        print("run with CVPP_SITL_AOT=0 (the build needs numba's JIT of every kernel)",
              file=sys.stderr)
        return 2
    import fcntl  # POSIX: where gcc and numba.pycc's toolchain are at home

    where = cache_dir()
    where.mkdir(parents=True, exist_ok=True)
    with open(where / "kernels.lock", "w") as lock:
        try:
            fcntl.flock(lock, fcntl.LOCK_EX | (fcntl.LOCK_NB if background else 0))
        except BlockingIOError:
            return 0  # another build is running
        key = _kernels.build_key()
        if built() is not None:
            return 0
        try:
            out = build(key, warm_up)
        except Exception as err:  # any failure: the JIT serves, and one line says why
            reason = f"{type(err).__name__}: {err}".splitlines()[0][:300]
            try:
                _failed_marker(key).write_text(reason + "\n")
            except OSError:
                pass
            print(f"kernels: build failed: {reason}", file=sys.stderr)
            return 1
        _failed_marker(key).unlink(missing_ok=True)
        _prune(out)
        print(f"kernels: built {out}")
    return 0


def build(key: str, warm_up: Callable[[], None]) -> Path:
    """Fly the warm-up, compile what it called, and publish ``kernels-<key>/``."""
    compiler = _c_compiler()
    t0 = time.process_time()
    warm_up()
    if _kernels.build_key() != key:
        raise RuntimeError("the sources changed during the build")
    exports = signatures()
    final = _kernels.build_dir(key)
    tmp = Path(tempfile.mkdtemp(prefix=final.name + ".", suffix=".tmp", dir=final.parent))
    try:
        from numba.pycc import CC

        cc = CC(_kernels.MODULE_NAME)
        cc.output_dir = str(tmp)
        manifest_kernels: dict = {}
        for i, (name, fn, sig, specs) in enumerate(exports):
            symbol = f"k{i}"
            cc.export(symbol, sig)(fn)
            manifest_kernels.setdefault(name, []).append((symbol, specs))
        cc.compile()
        guard_file = _compile_guard(compiler, tmp)
        manifest = {"key": key, "module_file": cc.output_file, "guard_file": guard_file,
                    "kernels": manifest_kernels, "cpu_s": time.process_time() - t0}
        (tmp / "manifest.pickle").write_bytes(pickle.dumps(manifest))
        try:
            os.rename(tmp, final)
        except OSError:
            if not (final / "manifest.pickle").is_file():
                raise
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return final


def signatures() -> list:
    """(name, function, numba signature, guard specs) of every compiled signature of every
    kernel a build may serve."""
    out = []
    for name, k in _kernels.KERNELS.items():
        if k.jit is None or not _kernels.servable(k):
            continue
        for cres in list(k.jit.overloads.values()):
            specs = [_spec(t) for t in cres.signature.args]
            if all(s is not None for s in specs):
                out.append((name, k.jit.py_func, cres.signature, specs))
    return out


def _spec(t):
    """The guard's spec of a numba type (None: not one the guard checks)."""
    from numba.core import types
    from numba.np.numpy_support import as_dtype

    if isinstance(t, types.Array) and t.layout in "CFA":
        # numba types an array by dtype, ndim, layout and writeable (not its aligned flag)
        return ("a", as_dtype(t.dtype), t.ndim, t.layout, bool(t.mutable))
    if t == types.float64:
        return ("f",)
    if t == types.int64:
        return ("i",)
    if t == types.boolean:
        return ("b",)
    return None


def _c_compiler() -> list[str]:
    """``$CC``, else the compiler Python was built with (as setuptools and numba.pycc take)."""
    cc = shlex.split(os.environ.get("CC") or sysconfig.get_config_var("CC") or "cc")
    if not cc or shutil.which(cc[0]) is None:
        raise RuntimeError(f"no C compiler ({' '.join(cc) or 'cc'} not found)")
    return cc


def _compile_guard(cc: list[str], where: Path) -> str:
    import numpy as np

    name = _kernels.GUARD_NAME + (sysconfig.get_config_var("EXT_SUFFIX") or ".so")
    cmd = [*cc, "-shared", "-fPIC", "-O2", "-I", sysconfig.get_paths()["include"],
           "-I", np.get_include(), str(_kernels.GUARD_SOURCE), "-o", str(where / name)]
    done = subprocess.run(cmd, capture_output=True, text=True)
    if done.returncode != 0:
        raise RuntimeError(f"the guard did not compile: {done.stderr.strip()[:200]}")
    return name


def _prune(keep: Path) -> None:
    """Drop all but the newest few builds (of other source versions)."""
    builds = sorted((p for p in keep.parent.glob("kernels-*") if p.is_dir() and p != keep),
                    key=lambda p: p.stat().st_mtime, reverse=True)
    for old in builds[KEEP_BUILDS - 1:]:
        shutil.rmtree(old, ignore_errors=True)
