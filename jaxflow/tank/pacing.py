"""The tank emulator's clock: control ticks in wall time, and the watchdog's limit.

Fan et al. (2020), §2: the lab program inquires the state and decides an action at
10 Hz. In the emulator tank time runs ``speedup`` times faster than wall time: tick
``k`` of a tow falls ``k`` control intervals (``TankFacts.dt / speedup`` wall
seconds each) after the tow's start. With ``lockstep`` there are no ticks (each
``tank.step`` advances one interval at once) and the watchdog waits ``watchdog_s``
wall seconds instead of :data:`WATCHDOG_INTERVALS` control intervals.
"""

from __future__ import annotations

import math

from jaxflow.tank.protocol import TankFacts

#: Control intervals of silence (while live) after which the watchdog stops the motors.
WATCHDOG_INTERVALS = 3


class Pacing:
    """Wall-clock arithmetic of one emulator: ticks from the tow's start ``t0``
    (:meth:`start`), the watchdog's limit, the monitor thread's polling period.
    ``clock`` is the wall clock (``time.monotonic``)."""

    def __init__(
        self,
        facts: TankFacts,
        *,
        speedup: float,
        lockstep: bool,
        watchdog_s: float,
        clock,
    ):
        self.facts = facts
        self.speedup = float(speedup)
        self.lockstep = bool(lockstep)
        self.clock = clock
        self.interval_wall = facts.dt / self.speedup
        self.watchdog_limit_s = (
            float(watchdog_s)
            if self.lockstep
            else WATCHDOG_INTERVALS * self.interval_wall
        )
        period = self.interval_wall / 10 if not self.lockstep else watchdog_s / 20
        self.monitor_period = min(max(period, 0.0005), 0.05)
        self.t0 = 0.0  # wall clock at the tow's start

    def start(self) -> float:
        """A tow starts now: its ticks count from this wall time (returned)."""
        self.t0 = self.clock()
        return self.t0

    def tick_wall(self, k: int) -> float:
        """The wall time of the tow's tick ``k`` (the end of interval ``k - 1``)."""
        return self.t0 + k * self.interval_wall

    def tick_index(self, now: float) -> int:
        """The last tick at or before wall time ``now``."""
        return int(math.floor((now - self.t0) / self.interval_wall + 1e-9))

    def paced_tank_time(self) -> float:
        """Tank time of a paced tow in progress, by the wall clock."""
        return float(min((self.clock() - self.t0) * self.speedup, self.facts.tow_s))

    def limit_words(self) -> str:
        """The watchdog's limit, for its abort message."""
        if self.lockstep:
            return f"{self.watchdog_limit_s:.3g} s"
        return (
            f"{WATCHDOG_INTERVALS} control intervals = "
            f"{self.watchdog_limit_s:.3g} s at speedup {self.speedup:g}"
        )
