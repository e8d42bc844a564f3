"""The MAVLink parameter protocol over a :class:`cvpp_sitl.autopilot.paramstore.ParamStore`.

- PARAM_REQUEST_LIST: every parameter, in index order, to the requesting link, a few per poll
  (``burst``) so a list never floods one datagram burst. A 14-byte request makes ~2 KB of
  replies, so each link gets at most one list per ``list_interval_us`` of simulated time (2 s):
  a request while its list is still going out, or sooner than that after the last one started,
  is ignored (counted in ``lists_refused``); the client's own retries of missing values by
  PARAM_REQUEST_READ are always answered.
- PARAM_REQUEST_READ: by index (``param_index >= 0``) or by name (``-1``); unknown ones are
  ignored, as ArduPilot does (the client times out).
- PARAM_SET: validated by the store. Accepted: PARAM_VALUE with the new value to every link (so
  every ground station updates) and a :class:`~cvpp_sitl.autopilot.commands.ParamChanged`. Refused:
  PARAM_VALUE with the unchanged value and a STATUSTEXT with the reason, both to the sender's link.
  The type field of PARAM_SET is not trusted: the table's type decides.

Values go as float: INT32 as a plain C cast (ArduPilot style; AUTOPILOT_VERSION announces
PARAM_ENCODE_C_CAST), so an INT32 arrives as e.g. ``1.0`` and must be integral.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Callable

from cvpp_sitl.autopilot.commands import Origin, ParamChanged
from cvpp_sitl.autopilot.paramstore import ParamError, ParamStore
from cvpp_sitl.autopilot.vocabulary import Severity

from .dialect import mavlink as mav

__all__ = ["ParamService"]

SendFn = Callable[[int | None, mav.MAVLink_message], None]
TextFn = Callable[[int | None, Severity, str], None]


def _name(raw) -> str:
    """PARAM_*.param_id as text (pymavlink gives str; junk bytes give a name that never matches)."""
    if isinstance(raw, bytes | bytearray):
        raw = raw.decode("ascii", "replace")
    return str(raw).split("\x00", 1)[0]


class ParamService:
    """Parameter protocol state: pending list transfers per link."""

    def __init__(self, store: ParamStore, send: SendFn, text: TextFn, burst: int = 5,
                 list_interval_us: int = 2_000_000) -> None:
        if burst < 1:
            raise ValueError(f"param burst must be >= 1, got {burst}")
        self._store = store
        self._send = send
        self._text = text
        self._burst = burst
        self._lists: dict[int, deque[int]] = {}
        self.list_interval_us = list_interval_us
        self._list_started: dict[int, int] = {}  # link -> simulated time its last list started
        self.lists_refused = 0

    @property
    def store(self) -> ParamStore:
        return self._store

    def param_value(self, index: int) -> mav.MAVLink_message:
        d = self._store.definition(index)
        return mav.MAVLink_param_value_message(
            param_id=d.name.encode("ascii"),
            param_value=self._store.wire_value(d.name),
            param_type=int(d.type),
            param_count=len(self._store),
            param_index=index,
        )

    def request_list(self, link_id: int, now_us: int = 0) -> bool:
        """Start a list transfer to ``link_id``; False if refused by the rate limit."""
        last = self._list_started.get(link_id)
        if link_id in self._lists or (last is not None
                                      and 0 <= now_us - last < self.list_interval_us):
            self.lists_refused += 1
            return False
        if len(self._list_started) >= 1024:  # forget links no limit can still refer to
            cutoff = now_us - self.list_interval_us
            self._list_started = {k: t for k, t in self._list_started.items() if t > cutoff}
        self._list_started[link_id] = now_us
        self._lists[link_id] = deque(range(len(self._store)))
        return True

    def request_read(self, msg, link_id: int) -> None:
        index = msg.param_index
        if index < 0:
            name = _name(msg.param_id)
            if name not in self._store:
                return
            index = self._store.index_of(name)
        elif index >= len(self._store):
            return
        self._send(link_id, self.param_value(index))

    def param_set(self, msg, link_id: int, origin: Origin) -> ParamChanged | None:
        name = _name(msg.param_id)
        if name not in self._store:
            return None  # unknown: ignored, as ArduPilot
        index = self._store.index_of(name)
        value = float(msg.param_value)
        try:
            self._store.set(name, value)
        except ParamError as err:
            self._send(link_id, self.param_value(index))
            self._text(link_id, Severity.WARNING, f"PARAM_SET refused: {err}")
            return None
        self._send(None, self.param_value(index))
        return ParamChanged(name=name, value=self._store.get(name), origin=origin)

    def announce(self, name: str) -> None:
        """Broadcast PARAM_VALUE of ``name`` (after the runtime changed it itself)."""
        self._send(None, self.param_value(self._store.index_of(name)))

    def poll(self) -> None:
        """Send the next few PARAM_VALUEs of every list transfer in progress."""
        for link_id in list(self._lists):
            pending = self._lists[link_id]
            for _ in range(min(self._burst, len(pending))):
                self._send(link_id, self.param_value(pending.popleft()))
            if not pending:
                del self._lists[link_id]

    @property
    def busy(self) -> bool:
        """True while a PARAM_REQUEST_LIST is still being answered."""
        return bool(self._lists)
