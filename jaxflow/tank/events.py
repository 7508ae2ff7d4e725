"""The tank emulator's event log: one JSON line per event (``--log FILE``).

:class:`EventLog` is what :class:`jaxflow.tank.emulator.TankEmulator` and the lab
client (:mod:`jaxflow.tank.lab`) write their events to.
"""

from __future__ import annotations

import json
import os
import threading
import time


class EventLog:
    """JSON lines of events, each with the wall time (``wall``, Unix seconds) and the
    fields given (tank time as ``tank_t``); thread-safe, flushed per line. ``None``
    logs nothing."""

    def __init__(self, target=None):
        self._lock = threading.Lock()
        self._own = isinstance(target, str | os.PathLike)
        self._file = open(target, "a", encoding="utf-8") if self._own else target

    def __call__(self, event: str, **fields) -> None:
        if self._file is None:
            return
        record = {"event": event, "wall": time.time(), **fields}
        line = json.dumps(record, default=float)
        with self._lock:
            self._file.write(line + "\n")
            self._file.flush()

    def close(self) -> None:
        with self._lock:
            if self._own and self._file is not None:
                self._file.close()
            self._file = None
