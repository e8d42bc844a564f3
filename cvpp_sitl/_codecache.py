"""The package's compiled code, cached where Python writes no bytecode (issue 14: start-up).

Python keeps each module's compiled code in ``__pycache__``, but not when
``PYTHONDONTWRITEBYTECODE`` is set (as in this project's environment), and a checkout or a merge
leaves the cached files older than their sources. Then every ``cvpp-sitl run`` compiled the
package anew: ~0.35 s of its start-up (the 25,000-line generated dialect alone 0.35 s and a
~65 MB compiler peak that stays in the process's memory arenas; loading it compiled costs
0.04 s and ~6 MB).

So, only where Python would not write bytecode (``sys.dont_write_bytecode``), the package's own
modules (``cvpp_sitl.*``, but not the pytest plugin in ``testing/``, whose asserts pytest
rewrites) are loaded by :class:`CachedCodeLoader`: Python's ``__pycache__`` file when it is
fresh, else a copy of the code object (``marshal``) in the cache directory of the gains
(``$CVPP_SITL_CACHE_DIR``, else ``$XDG_CACHE_HOME/cvpp-sitl``, else ``~/.cache/cvpp-sitl``),
keyed by a SHA-256 of the source, its path and the interpreter's bytecode magic number: a
changed source or another Python compiles anew (and replaces that checkout's older file of the
module; two checkouts keep a file each). An
unreadable or foreign file is compiled again; a directory that cannot be written only costs the
compilation. This is package bootstrap, not a layer: ``cvpp_sitl/__init__.py`` installs it
before any layer is imported.
"""

from __future__ import annotations

import hashlib
import importlib.machinery
import importlib.util
import marshal
import os
import sys
import tempfile
from pathlib import Path

__all__ = ["cache_dir", "CachedCodeLoader", "CachedCodeFinder", "install"]

#: bump when the file layout changes
FORMAT = 1


def cache_dir() -> Path:
    """The package's cache directory, of the compiled code and of the H∞ gains
    (:mod:`cvpp_sitl.control.gain_cache`): ``$CVPP_SITL_CACHE_DIR``, else
    ``$XDG_CACHE_HOME/cvpp-sitl``, else ``~/.cache/cvpp-sitl``."""
    env = os.environ.get("CVPP_SITL_CACHE_DIR")
    if env:
        return Path(env)
    xdg = os.environ.get("XDG_CACHE_HOME")
    return (Path(xdg) if xdg else Path.home() / ".cache") / "cvpp-sitl"


def _pycache_fresh(source: str) -> bool:
    """Python's own ``__pycache__`` file of ``source`` exists and matches the source's mtime
    and size (what the import system checks for a timestamp-validated file)."""
    try:
        head = Path(importlib.util.cache_from_source(source)).read_bytes()[:16]
        st = os.stat(source)
    except (OSError, NotImplementedError, ValueError):
        return False
    return (len(head) == 16 and head[:4] == importlib.util.MAGIC_NUMBER
            and int.from_bytes(head[4:8], "little") == 0
            and int.from_bytes(head[8:12], "little") == int(st.st_mtime) & 0xFFFFFFFF
            and int.from_bytes(head[12:16], "little") == st.st_size & 0xFFFFFFFF)


class CachedCodeLoader(importlib.machinery.SourceFileLoader):
    """A source loader whose compiled code comes from the cache directory when Python's own
    ``__pycache__`` cannot serve it (see the module docstring)."""

    def get_code(self, fullname: str):
        path = self.get_filename(fullname)
        try:
            where = cache_dir()
        except (RuntimeError, KeyError, OSError):  # no home directory: Python's own way
            where = None
        if where is None or _pycache_fresh(path):
            return super().get_code(fullname)
        source = self.get_data(path)
        key = hashlib.sha256(FORMAT.to_bytes(2, "little") + importlib.util.MAGIC_NUMBER
                             + path.encode() + b"\0" + source).hexdigest()
        # one file per module and checkout: a newer source replaces only its own older file
        stem = f"code-{fullname}-{hashlib.sha256(path.encode()).hexdigest()[:8]}-"
        file = where / f"{stem}{key[:32]}.marshal"
        try:
            code = marshal.loads(file.read_bytes())
            if hasattr(code, "co_code") and code.co_filename == path:
                return code
        except (OSError, EOFError, ValueError, TypeError):
            pass  # absent, truncated or foreign: compile anew
        code = self.source_to_code(source, path)
        _store(where, stem, file, marshal.dumps(code))
        return code


class CachedCodeFinder:
    """Finds ``prefix.*`` modules as the path finder does, loaded by :class:`CachedCodeLoader`
    (``exclude``: name prefixes left to the other finders)."""

    def __init__(self, prefix: str, exclude: tuple[str, ...] = ()):
        self.prefix = prefix + "."
        self.exclude = exclude

    def find_spec(self, name, path=None, target=None):
        if not name.startswith(self.prefix) or name.startswith(self.exclude):
            return None
        spec = importlib.machinery.PathFinder.find_spec(name, path, target)
        if spec is not None and type(spec.loader) is importlib.machinery.SourceFileLoader:
            spec.loader = CachedCodeLoader(spec.loader.name, spec.loader.path)
        return spec

    def invalidate_caches(self) -> None:
        pass


def install(package: str, exclude: tuple[str, ...] = ()) -> CachedCodeFinder | None:
    """Put a :class:`CachedCodeFinder` for ``package`` first on ``sys.meta_path`` where Python
    writes no bytecode (else its own cache serves: None)."""
    if not sys.dont_write_bytecode:
        return None
    for f in sys.meta_path:
        if isinstance(f, CachedCodeFinder) and f.prefix == package + ".":
            return f
    finder = CachedCodeFinder(package, exclude)
    sys.meta_path.insert(0, finder)
    return finder


def _store(where: Path, stem: str, path: Path, data: bytes) -> None:
    """Write ``data`` to ``path`` atomically and drop the module's older files (``stem*``); a
    directory that cannot be written is skipped."""
    try:
        where.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=where, prefix=path.name, suffix=".tmp")
        try:
            with os.fdopen(fd, "wb") as f:
                f.write(data)
            os.replace(tmp, path)
        except BaseException:
            os.unlink(tmp)
            raise
        for old in where.glob(stem + "*.marshal"):
            if old != path:
                old.unlink(missing_ok=True)
    except OSError:
        pass
