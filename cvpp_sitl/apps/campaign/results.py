"""The results folder of a campaign: a manifest, one Parquet file per finished chunk.

Layout of ``OUT/``::

    campaign.json                              the spec (normalised), its digest, the layout
    chunks/trials-000000000-000000050.parquet  rows of trials [0, 50), one row per trial
    summary.json                               written when the campaign is complete

A chunk file is written to a temporary name in the same folder and renamed into place
(``os.replace``, atomic on POSIX), so a file that exists is complete; an interrupted campaign
leaves only finished chunks behind (and perhaps a ``.tmp-*`` file, removed on the next start).
The finished trials are read back from the file names, so a resume redoes nothing that is done,
even with another chunk size; the manifest's digest must match the spec (a different campaign in
the same folder is refused).
"""

from __future__ import annotations

import json
import os
import re
import uuid
from pathlib import Path

from .spec import CampaignSpec, SpecError

MANIFEST = "campaign.json"
CHUNKS = "chunks"
_CHUNK_RE = re.compile(r"^trials-(\d{9})-(\d{9})\.parquet$")


def chunk_name(start: int, stop: int) -> str:
    return f"trials-{start:09d}-{stop:09d}.parquet"


def _write_atomic(path: Path, data: bytes) -> None:
    tmp = path.with_name(f".tmp-{uuid.uuid4().hex}-{path.name}")
    with open(tmp, "wb") as fh:
        fh.write(data)
        fh.flush()
        os.fsync(fh.fileno())
    os.replace(tmp, path)


class ResultsDir:
    """One campaign's results folder (see the module docstring)."""

    def __init__(self, path: str | Path):
        self.path = Path(path)
        self.chunks = self.path / CHUNKS

    # -- manifest --------------------------------------------------------------------------------
    def manifest(self) -> dict | None:
        p = self.path / MANIFEST
        if not p.exists():
            return None
        try:
            return json.loads(p.read_text(encoding="utf-8"))
        except (OSError, json.JSONDecodeError) as exc:
            raise SpecError(f"{p}: not a campaign manifest ({exc})") from None

    def prepare(self, spec: CampaignSpec, vehicle_theory: dict) -> bool:
        """Create the folder for ``spec``, or check it holds the same campaign; True if resumed."""
        m = self.manifest()
        if m is not None:
            if m.get("digest") != spec.digest():
                raise SpecError(
                    f"{self.path} holds another campaign ({m.get('name')!r}, digest "
                    f"{str(m.get('digest'))[:12]}); this spec's digest is {spec.digest()[:12]}: "
                    "choose another --out folder")
            self._clean_tmp()
            return True
        self.chunks.mkdir(parents=True, exist_ok=True)
        from cvpp_sitl import __version__

        manifest = {"name": spec.name, "digest": spec.digest(), "cvpp_sitl": __version__,
                    "spec": spec.to_dict(), "theory": vehicle_theory}
        _write_atomic(self.path / MANIFEST, json.dumps(manifest, indent=2).encode())
        return False

    def _clean_tmp(self) -> None:
        if self.chunks.exists():
            for p in self.chunks.glob(".tmp-*"):
                p.unlink(missing_ok=True)

    # -- chunks ------------------------------------------------------------------------------------
    def done(self) -> list[tuple[int, int]]:
        """Finished trial ranges [start, stop), sorted; overlapping files are an error."""
        if not self.chunks.exists():
            return []
        out = []
        for p in self.chunks.iterdir():
            m = _CHUNK_RE.match(p.name)
            if m:
                out.append((int(m.group(1)), int(m.group(2))))
        out.sort()
        for (a0, b0), (a1, b1) in zip(out, out[1:], strict=False):
            if a1 < b0:
                raise SpecError(f"{self.chunks}: chunks {chunk_name(a0, b0)} and "
                                f"{chunk_name(a1, b1)} overlap")
        return out

    def write_chunk(self, start: int, stop: int, table) -> Path:
        import pyarrow as pa
        import pyarrow.parquet as pq

        if table.num_rows != stop - start:
            raise ValueError(f"chunk [{start}, {stop}) has {table.num_rows} rows")
        sink = pa.BufferOutputStream()
        pq.write_table(table, sink, compression="zstd")
        path = self.chunks / chunk_name(start, stop)
        _write_atomic(path, sink.getvalue().to_pybytes())
        return path

    def read(self, columns: list[str] | None = None):
        """All finished rows as one ``pyarrow.Table`` sorted by trial."""
        import pyarrow as pa
        import pyarrow.parquet as pq

        files = [self.chunks / chunk_name(a, b) for a, b in self.done()]
        if not files:
            raise SpecError(f"{self.path}: no finished chunks (is it a campaign results folder?)")
        table = pa.concat_tables([pq.read_table(f, columns=columns) for f in files])
        return table

    def differing_columns(self, other: ResultsDir) -> list[str]:
        """Columns whose values differ from ``other``'s, bit for bit (nan included); [] when the
        two folders hold the same rows. Raises if the row counts or schemas differ."""
        import numpy as np

        a, b = self.read(), other.read()
        if a.schema != b.schema or a.num_rows != b.num_rows:
            raise ValueError(f"{self.path} and {other.path}: different columns or row counts "
                             f"({a.num_rows} and {b.num_rows} rows)")
        out = []
        for name in a.column_names:
            x = a.column(name).to_numpy(zero_copy_only=False)
            y = b.column(name).to_numpy(zero_copy_only=False)
            if x.dtype == np.float64:
                x, y = x.view(np.int64), y.view(np.int64)
            if not np.array_equal(x, y):
                out.append(name)
        return out

    def write_summary(self, summary: dict) -> None:
        _write_atomic(self.path / "summary.json", json.dumps(summary, indent=2).encode())


def plan_chunks(spec: CampaignSpec, done: list[tuple[int, int]]) -> list[tuple[int, int]]:
    """The trial ranges still to run: the complement of ``done`` in [0, trials), cut at cell
    boundaries (a hover chunk is one cell) and into pieces of at most ``chunk_trials``."""
    per_cell, size, total = spec.trials_per_cell, spec.chunk_trials, spec.trials
    gaps = []
    at = 0
    for a, b in done:
        if a > at:
            gaps.append((at, min(a, total)))
        at = max(at, b)
    if at < total:
        gaps.append((at, total))
    out = []
    for a, b in gaps:
        while a < b:
            cell_end = (a // per_cell + 1) * per_cell
            stop = min(b, cell_end, a + size)
            out.append((a, stop))
            a = stop
    return out
