"""The tank emulator's watchdog: zero the motors when the agent falls silent.

A thread beside the protocol T server: it keeps the tow up to the wall clock between
requests (paced ticks, the end of the tow, the carriage's return) and aborts a live
tow whose agent sent no ``tank.step`` for the limit of :class:`Pacing` (three
control intervals, or ``watchdog_s`` wall seconds in lockstep).
"""

from __future__ import annotations

import threading
import xmlrpc.client

from jaxflow.tank import protocol
from jaxflow.tank.pacing import Pacing
from jaxflow.tank.tow import RETURNING, TOWING, Tow


class Watchdog:
    """The monitor thread of one :class:`Tow` (started at once; :meth:`close`)."""

    def __init__(self, tow: Tow, pacing: Pacing):
        self.tow, self.pacing = tow, pacing
        self._closed = threading.Event()
        self._kick = threading.Event()  # wakes the monitor when a tow starts
        self._thread = threading.Thread(
            target=self._run, name="tank-watchdog", daemon=True
        )
        self._thread.start()

    def kick(self) -> None:
        """A tow started: watch it closely from now on."""
        self._kick.set()

    def close(self) -> None:
        """Stop the thread (waits up to 2 s)."""
        self._closed.set()
        self._kick.set()
        self._thread.join(timeout=2.0)

    def _run(self) -> None:
        tow = self.tow
        while not self._closed.is_set():
            # Fine-grained only while a tow or a return is on; idle, it sleeps
            # until start_episode kicks it.
            busy = tow.state in (TOWING, RETURNING)
            self._kick.wait(self.pacing.monitor_period if busy else 0.25)
            self._kick.clear()
            with tow.cond:
                try:
                    now = tow.refresh()
                    self._watch(now)
                except xmlrpc.client.Fault:
                    pass  # the backend failed: the tow is aborted and logged
                except Exception as err:  # noqa: BLE001 - the watchdog must live on
                    tow.log(
                        "fault",
                        method="watchdog",
                        code=protocol.INTERNAL,
                        message=f"{type(err).__name__}: {err}",
                    )

    def _watch(self, now: float) -> None:
        tow, limit = self.tow, self.pacing.watchdog_limit_s
        if tow.state != TOWING or tow.pending or tow.live_wall is None:
            return
        if tow.k < tow.facts.n_still:
            return
        silence = now - max(tow.last_seen, tow.live_wall)
        if silence > limit:
            tank_t = tow.tank_time()
            tow.abort(
                f"watchdog: no tank.step for {silence:.3f} s of wall time while "
                f"live (limit {self.pacing.limit_words()}); motors zeroed at tank "
                f"t = {tank_t:.2f} s"
            )
            tow.log(
                "watchdog",
                episode=tow.episode,
                tank_t=tank_t,
                silence_s=silence,
                limit_s=limit,
                motors=[0.0, 0.0],
            )
