"""The package's compiled kernels: built ahead of time when a build matches, else numba's JIT.

Every kernel module decorates its kernels with this module's :func:`njit` (the options of
``numba.njit``: ``@njit(cache=True)``, ``@njit(cache=True, parallel=True)``) instead of
``numba.njit``. At import it serves, per kernel:

- where a build of the kernels exists (``cvpp_sitl.apps.kernels`` makes it, see there for
  when) and matches :func:`build_key` (the sources of every layer that has kernels, this file,
  the guard's C source, the builder, the versions of Python, NumPy, numba and llvmlite): the
  kernel compiled ahead of time (numba.pycc, the same compiler and code as the JIT, run once)
  behind a type guard (``_kernel_guard.c``) that checks each call's arguments against the
  signatures the build compiled and hands any other call to numba's JIT of the same function.
  The process then never imports numba (90 MB and ~0.5 s of start-up: issue 14's budget is
  150 MB and 1 s for ``run``) and a call costs less than numba's dispatcher, which types every
  argument;
- otherwise (no build, a stale one, ``CVPP_SITL_AOT=0``): ``numba.njit(**options)(function)``,
  exactly as without this module.

A build is keyed by whole source files, so any change to a kernel, to a kernel's callee or to a
module constant a kernel reads (kernels live in model/, control/ and autopilot/ and read only
what those layers define: the layers import one way) makes it stale: the JIT serves until the
next build, never stale code. A kernel the build did not compile (a new one, a parallel one, one
outside those layers: those stay JIT-only) or a call with other argument types goes to numba's
JIT, imported then.

This is package bootstrap, not a layer (like ``_codecache``): it imports nothing of the package
but the cache directory's rule.
"""

from __future__ import annotations

import hashlib
import importlib.machinery
import importlib.util
import os
import pickle
import sys
import types
from importlib import metadata
from pathlib import Path

from ._codecache import cache_dir

__all__ = ["njit", "numba", "build_key", "build_dir", "status", "KERNELS"]

#: bump when the build's layout changes
FORMAT = 1
PACKAGE = Path(__file__).resolve().parent
#: the layers whose sources key a build (the ones with kernels, and those below them)
KERNEL_LAYERS = ("model", "control", "autopilot")
GUARD_SOURCE = PACKAGE / "_kernel_guard.c"
#: the extension modules of a build
MODULE_NAME = "cvpp_sitl_kernels"
GUARD_NAME = "cvpp_sitl_kernel_guard"
#: njit options a build compiles as numba.pycc does (anything else stays JIT-only)
AOT_OPTIONS = {"cache": (True, False), "fastmath": (False,)}


class _LazyNumba(types.ModuleType):
    """``numba`` for the kernel modules' few uses outside kernels (thread counts): imported on
    first use. A kernel that names ``numba`` (``numba.prange``) gets the real module when it
    is compiled."""

    def __getattr__(self, name):
        import numba as real

        return getattr(real, name)


numba = _LazyNumba("numba")


class Kernel:
    """One decorated function: what it is (``py_func``, numba ``options``), what the module
    got (``served``: a guarded build or numba's dispatcher) and its JIT (made when needed)."""

    def __init__(self, py_func, options: dict):
        self.py_func = py_func
        self.options = options
        self.name = f"{py_func.__module__}.{py_func.__qualname__}"
        self.served = None
        self.jit = None

    def call_jit(self, *args, **kwargs):
        """The guard's fallback: numba's JIT of the same function."""
        return jit_of(self)(*args, **kwargs)


#: every decorated kernel by its name (``module.qualname``), in decoration order
KERNELS: dict[str, Kernel] = {}
_SERVED: dict[int, Kernel] = {}  # id(served object) -> its kernel


def build_key() -> str:
    """Hex SHA-256 of everything a build depends on (see the module docstring)."""
    h = hashlib.sha256(f"{FORMAT}\0{sys.version}\0{sys.implementation.cache_tag}\0".encode())
    for lib in ("numba", "llvmlite", "numpy"):
        try:
            v = metadata.version(lib)
        except metadata.PackageNotFoundError:
            v = "absent"
        h.update(f"{lib}={v}\0".encode())
    files = [PACKAGE / "_kernels.py", GUARD_SOURCE, PACKAGE / "apps" / "kernels.py"]
    for layer in KERNEL_LAYERS:
        files += sorted((PACKAGE / layer).rglob("*.py"))
    for f in files:
        h.update(f.relative_to(PACKAGE).as_posix().encode() + b"\0")
        h.update(hashlib.sha256(f.read_bytes()).digest())
    return h.hexdigest()


def build_dir(key: str | None = None) -> Path:
    """Where the build of ``key`` (default: the current sources') lives."""
    return cache_dir() / f"kernels-{(key or build_key())[:32]}"


class _Build:
    """A loaded build: the compiled module, the guard module and the manifest."""

    def __init__(self, where: Path, manifest: dict):
        self.where = where
        self.kernels: dict = manifest["kernels"]  # name -> [(symbol, specs), ...]
        self.module = _load_extension(MODULE_NAME, where / manifest["module_file"])
        self.guard = _load_extension(GUARD_NAME, where / manifest["guard_file"])


def _load_extension(name: str, path: Path):
    loader = importlib.machinery.ExtensionFileLoader(name, str(path))
    spec = importlib.util.spec_from_file_location(name, path, loader=loader)
    module = importlib.util.module_from_spec(spec)
    loader.exec_module(module)
    return module


_build: _Build | None = None
_status: str | None = None  # why the JIT serves, or where the build is


def _load_build() -> None:
    global _build, _status
    if os.environ.get("CVPP_SITL_AOT", "1") == "0":
        _status = "JIT (CVPP_SITL_AOT=0)"
        return
    try:
        key = build_key()
        where = build_dir(key)
        manifest = pickle.loads((where / "manifest.pickle").read_bytes())
        if manifest.get("key") != key:
            raise ValueError("foreign manifest")
        _build = _Build(where, manifest)
        _status = f"built ahead of time ({where})"
    except (OSError, ValueError, KeyError, EOFError, ImportError, pickle.UnpicklingError,
            RuntimeError) as e:  # RuntimeError: no home directory
        _build = None
        _status = f"JIT (no build for these sources: {type(e).__name__})"


def status() -> str:
    """How the kernels are served in this process (after the first kernel's import)."""
    return _status or "no kernel imported yet"


def njit(*args, **options):
    """``numba.njit``'s decorator, served by a build when one matches (module docstring)."""
    if args and callable(args[0]) and len(args) == 1 and not options:
        return _serve(args[0], {})
    if args:
        raise TypeError("njit takes options only: the signatures come from the build")
    return lambda fn: _serve(fn, options)


def _serve(fn, options: dict):
    if _status is None:
        _load_build()
    k = Kernel(fn, dict(options))
    if _build is None:
        k.served = k.jit = _numba_jit(fn, options)
    else:
        built = [] if not servable(k) else [
            (getattr(_build.module, symbol), specs) for symbol, specs in
            _build.kernels.get(k.name, ())]
        k.served = _build.guard.Guard(k.name, k.call_jit, built, fn)
    KERNELS[k.name] = k
    _SERVED[id(k.served)] = k
    return k.served


def servable(k: Kernel) -> bool:
    """Whether a build may serve ``k``: options pycc compiles alike (not ``parallel``), and a
    module in :data:`KERNEL_LAYERS`, whose sources key the build (a kernel elsewhere could
    change without the key noticing: it stays numba's JIT)."""
    parts = k.py_func.__module__.split(".")
    return (len(parts) > 2 and parts[0] == "cvpp_sitl" and parts[1] in KERNEL_LAYERS
            and all(v in AOT_OPTIONS.get(o, ()) for o, v in k.options.items()))


def _numba_jit(fn, options: dict):
    """numba's JIT of ``fn``, exactly as ``numba.njit(**options)(fn)``; a kernel naming the
    lazy ``numba`` sees the real module."""
    import numba as real

    for name in _global_names(fn.__code__):
        if fn.__globals__.get(name) is numba:
            fn.__globals__[name] = real  # the module's global: the JIT has numba loaded anyway
    return real.njit(**options)(fn)


def _global_names(code) -> set[str]:
    names = set(code.co_names)
    for c in code.co_consts:
        if isinstance(c, types.CodeType):
            names |= _global_names(c)
    return names


def jit_of(k: Kernel):
    """numba's dispatcher of kernel ``k``. Where a build serves, the function is compiled with
    its globals' kernels (and modules holding kernels) swapped for their JITs, as numba can
    call only its own dispatchers from a kernel."""
    if k.jit is not None:
        return k.jit
    import numba as real

    fn = k.py_func
    swap = {}
    for name in _global_names(fn.__code__):
        v = fn.__globals__.get(name)
        if v is numba:
            swap[name] = real
        elif id(v) in _SERVED and _SERVED[id(v)].served is v:
            swap[name] = jit_of(_SERVED[id(v)])
        elif isinstance(v, types.ModuleType) and _holds_kernels(v):
            swap[name] = _jit_module(v)
    if swap:
        fn = types.FunctionType(fn.__code__, {**fn.__globals__, **swap}, fn.__name__,
                                fn.__defaults__, fn.__closure__)
        fn.__qualname__, fn.__doc__ = k.py_func.__qualname__, k.py_func.__doc__
    k.jit = real.njit(**k.options)(fn)
    return k.jit


def _holds_kernels(module) -> bool:
    return any(id(v) in _SERVED for v in vars(module).values())


_jit_modules: dict[str, types.ModuleType] = {}


def _jit_module(module) -> types.ModuleType:
    """A stand-in for ``module`` whose kernels are their JITs (for ``pl._step_one`` in a
    kernel)."""
    if module.__name__ not in _jit_modules:
        shadow = types.ModuleType(module.__name__)
        _jit_modules[module.__name__] = shadow
        shadow.__dict__.update({n: (jit_of(_SERVED[id(v)]) if id(v) in _SERVED else v)
                                for n, v in vars(module).items()})
    return _jit_modules[module.__name__]
