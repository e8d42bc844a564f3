"""The generated dialect's compiled code, cached even where Python writes no bytecode (issue 14).

``_mavlink_cvpp.py`` is 25,000 generated lines. Python compiles it in ~0.35 s and keeps the
compiler's ~65 MB peak in its memory arenas for the life of the process; loading it compiled
costs ~0.04 s and ~6 MB. Python caches the compiled code in ``__pycache__``, but not when
``PYTHONDONTWRITEBYTECODE`` is set (as in this project's environment), nor where a checkout or a
merge left the cached file older than the source: then every ``cvpp-sitl run`` compiled it
anew, which was a third of its start-up and half of its resident memory.

:func:`import_cached` imports a module as usual when Python's own cache is fresh or Python may
write it, and else from a copy of its code object (``marshal``) in the cache directory of the
gains (``$CVPP_SITL_CACHE_DIR``, else ``$XDG_CACHE_HOME/cvpp-sitl``, else
``~/.cache/cvpp-sitl``), keyed by a SHA-256 of the source and the interpreter's bytecode magic
number: a changed source or another Python compiles anew. An unreadable or foreign file is
compiled again; a cache directory that cannot be written only costs the compilation.
"""

from __future__ import annotations

import hashlib
import importlib.util
import marshal
import os
import sys
import tempfile
from pathlib import Path
from types import ModuleType

__all__ = ["cache_dir", "import_cached"]

#: bump when the file layout changes
FORMAT = 1


def cache_dir() -> Path:
    """The gains' cache directory (the same rule as :func:`cvpp_sitl.control.gain_cache.cache_dir`,
    repeated here so that importing the link needs no NumPy)."""
    env = os.environ.get("CVPP_SITL_CACHE_DIR")
    if env:
        return Path(env)
    xdg = os.environ.get("XDG_CACHE_HOME")
    return (Path(xdg) if xdg else Path.home() / ".cache") / "cvpp-sitl"


def _pycache_fresh(source: Path) -> bool:
    """Python's own ``__pycache__`` file of ``source`` exists and matches its mtime and size
    (what the import system checks for a timestamp-validated file)."""
    try:
        pyc = Path(importlib.util.cache_from_source(str(source)))
        head = pyc.read_bytes()[:16]
        st = source.stat()
    except (OSError, NotImplementedError, ValueError):
        return False
    return (len(head) == 16 and head[:4] == importlib.util.MAGIC_NUMBER
            and int.from_bytes(head[4:8], "little") == 0
            and int.from_bytes(head[8:12], "little") == int(st.st_mtime) & 0xFFFFFFFF
            and int.from_bytes(head[12:16], "little") == st.st_size & 0xFFFFFFFF)


def import_cached(name: str) -> ModuleType:
    """``importlib.import_module(name)``, from the cached code object where Python would
    compile the source (see the module docstring)."""
    if name in sys.modules:
        return sys.modules[name]
    spec = importlib.util.find_spec(name)
    origin = None if spec is None or not spec.has_location else spec.origin
    if origin is None or not origin.endswith(".py"):
        return importlib.import_module(name)
    source_path = Path(origin)
    if not sys.dont_write_bytecode or _pycache_fresh(source_path):
        return importlib.import_module(name)  # Python's own cache serves (or will)
    source = source_path.read_bytes()
    key = hashlib.sha256(FORMAT.to_bytes(2, "little") + importlib.util.MAGIC_NUMBER
                         + origin.encode() + b"\0" + source).hexdigest()
    path = cache_dir() / f"code-{name.rpartition('.')[2].lstrip('_')}-{key[:32]}.marshal"
    code = None
    try:
        code = marshal.loads(path.read_bytes())
    except (OSError, EOFError, ValueError, TypeError):
        pass  # absent, truncated or foreign: compile anew
    if code is None or not hasattr(code, "co_code"):
        code = compile(source, origin, "exec", dont_inherit=True)
        _store(path, marshal.dumps(code))
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module
    try:
        exec(code, module.__dict__)
    except BaseException:
        del sys.modules[name]
        raise
    parent, _, child = name.rpartition(".")
    if parent:
        setattr(sys.modules[parent], child, module)
    return module


def _store(path: Path, data: bytes) -> None:
    """Write ``data`` to ``path`` atomically; a directory that cannot be written is skipped."""
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=path.name, suffix=".tmp")
        try:
            with os.fdopen(fd, "wb") as f:
                f.write(data)
            os.replace(tmp, path)
        except BaseException:
            os.unlink(tmp)
            raise
    except OSError:
        pass
