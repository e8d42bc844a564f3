"""The H∞ gains on disk, keyed by everything that determines them (issue 14: start-up).

The gains of :func:`cvpp_sitl.control.synthesis.default_gains` depend on the vehicle's
parameters, the design weights and the design code (and, in their last bits, the numerical
libraries that solve the Riccati equations). They are the same every run, yet the synthesis costs
0.2-0.3 s and python-control's import a second or more. So the first run designs them and stores
them in the user's cache directory (``$CVPP_SITL_CACHE_DIR``, else ``$XDG_CACHE_HOME/cvpp-sitl``,
else ``~/.cache/cvpp-sitl``) under a SHA-256 of:

- every field of :class:`~cvpp_sitl.model.params.VehicleParams` (a superset of the mass,
  inertia, arm and g the design reads: any change designs anew),
- every field of the design weights,
- the source of ``synthesis.py`` (the design code),
- the versions of python-control, slycot, SciPy and NumPy;

later runs load them (``numpy.load`` of the exact float64 arrays: identical to a fresh design,
which tests/test_synthesis.py checks). A missing, unreadable or foreign file is designed again;
a cache directory that cannot be written only costs the design each run.
"""

from __future__ import annotations

import hashlib
import json
import os
import tempfile
import zipfile
from collections.abc import Callable
from dataclasses import asdict
from importlib import metadata
from pathlib import Path

from cvpp_sitl._codecache import cache_dir  # the package's one cache directory
from cvpp_sitl.model.params import VehicleParams

from .controller import ControllerGains

__all__ = ["cache_dir", "gains_key", "load_or_design"]

#: bump when the file layout changes
FORMAT = 1
_LIBRARIES = ("control", "slycot", "scipy", "numpy")


def _version(name: str) -> str:
    try:
        return metadata.version(name)
    except metadata.PackageNotFoundError:
        return "absent"


def gains_key(vehicle: VehicleParams, weights) -> str:
    """Hex SHA-256 of what determines the default gains (see the module docstring)."""
    synthesis_py = Path(__file__).with_name("synthesis.py")
    what = {
        "format": FORMAT,
        "vehicle": asdict(vehicle),
        "weights": asdict(weights),
        "design_code": hashlib.sha256(synthesis_py.read_bytes()).hexdigest(),
        "libraries": {name: _version(name) for name in _LIBRARIES},
    }
    return hashlib.sha256(json.dumps(what, sort_keys=True, default=repr).encode()).hexdigest()


def load_or_design(vehicle: VehicleParams, weights,
                   design: Callable[[], ControllerGains]) -> ControllerGains:
    """The cached gains of (vehicle, weights), or ``design()`` stored for next time."""
    path = cache_dir() / f"gains-{gains_key(vehicle, weights)[:32]}.npz"
    try:
        return ControllerGains.load(path)
    except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile):
        pass  # absent, truncated or foreign: design anew
    gains = design()
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=".gains-", suffix=".npz")
        try:
            with os.fdopen(fd, "wb") as f:
                gains.save(f)
            os.replace(tmp, path)  # atomic: a concurrent reader sees the old file or the new
        except BaseException:
            Path(tmp).unlink(missing_ok=True)
            raise
    except OSError:
        pass  # a read-only home: design each run
    return gains


def cached_floats(kind: str, what: dict, compute: Callable[[], tuple[float, ...]]
                  ) -> tuple[float, ...]:
    """Floats computed once and kept in the cache directory under a SHA-256 of ``what`` (all
    that determines them: the arguments, the code, the libraries), e.g. the detector's observer
    noise figures, whose discrete Lyapunov solve would bring SciPy's linear algebra (13 MB,
    ~0.1 s) into every ``run`` (issue 14). Stored as JSON, whose float reprs read back to the
    same bits; an absent, unreadable or foreign file is computed again."""
    what = {"format": FORMAT, "kind": kind, **what}
    key = hashlib.sha256(json.dumps(what, sort_keys=True, default=repr).encode()).hexdigest()
    try:
        path = cache_dir() / f"{kind}-{key[:32]}.json"
    except RuntimeError:  # no home directory: compute each time
        return tuple(float(v) for v in compute())
    try:
        stored = json.loads(path.read_text())
        if isinstance(stored, list) and all(isinstance(v, float) for v in stored):
            return tuple(stored)
    except (OSError, ValueError):
        pass
    values = tuple(float(v) for v in compute())
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{kind}-", suffix=".json")
        try:
            with os.fdopen(fd, "w") as f:
                json.dump(list(values), f)
            os.replace(tmp, path)
        except BaseException:
            Path(tmp).unlink(missing_ok=True)
            raise
    except OSError:
        pass
    return values
