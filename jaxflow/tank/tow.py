"""The tank emulator's tow: protocol T's state machine and its lease.

Fan et al. (2020), §2 and Fig. 2: one episode is one 40 s tow, the control cylinders
held still for the first 4 s, then live; the carriage then returns for two minutes.
:class:`Tow` is that cycle - idle, towing (still, then live), finished, returning,
aborted - with the physics backend advanced one control interval at a time, the
tow's lease (one client per tow) and the words its faults use. It holds the one
lock of the emulator (:attr:`Tow.cond`); every method is called with it held.
"""

from __future__ import annotations

import hmac
import re
import secrets
import threading

from jaxflow.tank import protocol, rpc
from jaxflow.tank.events import EventLog
from jaxflow.tank.pacing import Pacing
from jaxflow.tank.protocol import TankFacts

IDLE, TOWING, FINISHED, RETURNING, ABORTED = (
    "idle",
    "towing",
    "finished",
    "returning",
    "aborted",
)
#: The form of the leases this tank hands out (``secrets.token_hex(16)``).
LEASE_FORM = re.compile(r"[0-9a-f]{32}")


class Tow:
    """The state of the tank and of its current tow (call with :attr:`cond` held).

    ``backend`` advances the physics (``reset()``, ``advance(x1, x2) -> dict`` with
    ``cd``, ``cl``); ``pacing`` is the clock; ``log`` the event log. :meth:`refuse`
    logs a fault and raises it (:func:`jaxflow.tank.rpc.fault`).
    """

    def __init__(self, facts: TankFacts, backend, pacing: Pacing, log: EventLog):
        self.facts, self.backend, self.pacing, self.log = facts, backend, pacing, log
        # One lock for the whole state machine; the condition wakes steps that wait
        # for a tick, start_episode calls that wait for the carriage, on any change.
        self.cond = threading.Condition()
        self.state = IDLE
        self.episode = 0  # tows started; the first is episode 1
        self.motors = (0.0, 0.0)
        self.k = 0  # control intervals of this tow advanced so far
        self.records: list[dict] = []
        self.return_end = 0.0  # wall clock when the carriage is back
        self.last_seen = 0.0  # wall clock of the last tank.step arrival or answer
        self.live_wall: float | None = None  # wall clock when control went live
        self.pending = 0  # tank.step calls in progress (the agent is not silent)
        self.reason = ""
        self.lease: str | None = None  # the tow's lease, until tank.end_episode
        self.steps_leased = self.steps_bare = 0  # tank.step calls served, this tow

    # -- transitions ------------------------------------------------------------------
    def start(self) -> dict:
        """Start the next tow (the tank is idle); returns ``{episode, lease}``."""
        self.episode += 1
        self.backend.reset()
        self.k = 0
        self.records = []
        self.motors = (0.0, 0.0)
        self.last_seen = self.pacing.start()
        self.live_wall = None
        self.reason = ""
        self.lease = secrets.token_hex(16)
        self.steps_leased = self.steps_bare = 0
        self.state = TOWING
        self.log("start_episode", episode=self.episode, tank_t=0.0)
        if self.facts.n_still == 0:  # no still part: live from the first tick
            self.live_wall = self.pacing.t0
            self.log("live", episode=self.episode, tank_t=0.0)
        self.cond.notify_all()
        return {"episode": int(self.episode), "lease": self.lease}

    def step(self, a1: float, a2: float) -> dict:
        """Apply ``(a1, a2)`` and return the record of the interval it acted on."""
        if self.pacing.lockstep:
            if self.k >= self.facts.n_still:
                self.motors = (a1, a2)
            return self.advance()
        # The interval in progress is k; the command takes effect for it (the lab
        # writes the motor voltages at once) and the answer comes at its end.
        k, episode = self.k, self.episode
        if k >= self.facts.n_still:
            self.motors = (a1, a2)
        deadline = self.pacing.tick_wall(k + 1)
        clock = self.pacing.clock
        while self.state == TOWING and clock() < deadline:
            self.cond.wait(deadline - clock())
            self.refresh()
        if self.state == ABORTED:
            self.refuse(protocol.ABORTED, "tank.step", self.aborted_words())
        if self.episode != episode or self.state not in (TOWING, FINISHED):
            self.refuse(
                protocol.WRONG_STATE,
                "tank.step",
                f"the tow ended while this step waited; the tank is "
                f"{self.state_words()}",
            )
        if self.state == TOWING:
            self.catch_up(max(k + 1, self.pacing.tick_index(clock())))
        return self.records[k]

    def advance(self) -> dict:
        """Advance the interval in progress with the motors as they are."""
        facts, k = self.facts, self.k
        live = k >= facts.n_still
        x1, x2 = self.motors if live else (0.0, 0.0)  # held still before live
        try:
            out = self.backend.advance(x1, x2)
        except Exception as err:  # noqa: BLE001 - the tow ends, the agent is told
            self.abort(f"the physics backend failed: {type(err).__name__}: {err}")
            self.refuse(protocol.ABORTED, "tank.step", self.aborted_words())
        self.k = k + 1
        record = protocol.step_reply(
            t=self.k / facts.control_hz,
            cd=out["cd"],
            cl=out["cl"],
            live=live,
            done=self.k >= facts.n_intervals,
        )
        self.records.append(record)
        if self.k == facts.n_still and self.live_wall is None:
            # Control goes live at the start of the next interval.
            self.live_wall = (
                self.pacing.clock()
                if self.pacing.lockstep
                else self.pacing.tick_wall(k + 1)
            )
            self.log("live", episode=self.episode, tank_t=record["t"])
        if record["done"]:
            self.state = FINISHED
            self.log(
                "tow_over",
                episode=self.episode,
                tank_t=record["t"],
                samples=self.samples(),
            )
            self.cond.notify_all()
        return record

    def catch_up(self, k_target: int) -> None:
        """Paced mode: advance every interval that has ended by tick ``k_target``."""
        k_target = min(k_target, self.facts.n_intervals)
        while self.state == TOWING and self.k < k_target:
            self.advance()

    def after_tow(self) -> dict:
        """The answer to a ``tank.step`` once the tow is over."""
        last = self.records[-1]
        return protocol.step_reply(
            t=self.facts.n_intervals / self.facts.control_hz,
            cd=last["cd"],
            cl=last["cl"],
            live=False,
            done=True,
        )

    def end(self, now: float, *, leased: bool = False) -> dict:
        """Stop the motors, end the tow, start the carriage's return."""
        if self.state == TOWING and not self.pacing.lockstep:
            self.catch_up(self.pacing.tick_index(now))
        self.motors = (0.0, 0.0)
        ended = self.state
        self.state = RETURNING
        self.lease = None  # the lease ends with its tow
        self.return_end = now + self.facts.reset_s / self.pacing.speedup
        samples = self.samples()
        self.log(
            "end_episode",
            episode=self.episode,
            state=ended,
            tank_t=self.k / self.facts.control_hz,
            samples=samples,
            reason=self.reason or None,
            leased=leased,
            steps_leased=self.steps_leased,
            steps_bare=self.steps_bare,
        )
        self.cond.notify_all()
        return {"episode": int(self.episode), "samples": int(samples)}

    def abort(self, reason: str) -> None:
        self.motors = (0.0, 0.0)
        self.state = ABORTED
        self.reason = reason
        self.cond.notify_all()

    def refresh(self) -> float:
        """Bring the state up to the wall clock: paced ticks that have passed, the
        end of the tow, the carriage's return. Returns the wall clock."""
        now = self.pacing.clock()
        if self.state == TOWING and not self.pacing.lockstep:
            self.catch_up(self.pacing.tick_index(now))
        if self.state == RETURNING and now >= self.return_end:
            self.state = IDLE
            self.log("carriage_back", episode=self.episode)
            self.cond.notify_all()
        return now

    def tank_time(self) -> float | None:
        if self.state in (IDLE, RETURNING):
            return None
        if self.pacing.lockstep or self.state != TOWING:
            return float(self.k / self.facts.control_hz)
        return self.pacing.paced_tank_time()

    def samples(self) -> int:
        """DAQ samples of the tow so far, the still part included."""
        return self.k * self.facts.n_daq

    # -- refusals ---------------------------------------------------------------------
    def refuse(self, code: int, method: str, message: str):
        self.log(
            "fault", method=method, code=code, message=message, episode=self.episode
        )
        raise rpc.fault(code, f"{method}: {message}")

    def check_owner(self, method: str, lease: str | None) -> None:
        """One client per tow (protocol T, docs/tank_protocol.md): a call without a
        lease is served as the table has it; one with a lease must carry this tow's.
        Call in a state with a tow (towing, finished, aborted)."""
        if lease is None:
            return
        if not LEASE_FORM.fullmatch(lease):
            # Not a lease this tank hands out: a malformed call, not a rival client.
            self.refuse(
                protocol.BAD_ARGUMENT,
                method,
                "the last argument must be the lease that tank.start_episode "
                f"returned (32 hex digits), got a string of {len(lease)} characters",
            )
        if self.lease is None or not hmac.compare_digest(lease, self.lease):
            self.refuse(
                protocol.WRONG_STATE,
                method,
                f"tow {self.episode} belongs to another client: the lease given is "
                f"not the one tank.start_episode gave for it (the tank is "
                f"{self.state_words()}); it stays its owner's: start yours once it "
                "has ended",
            )

    def motor_words(self) -> str:
        m1, m2 = self.motors
        return f"the motors keep the last valid command ({m1:g}, {m2:g})"

    def state_words(self) -> str:
        if self.state == TOWING:
            part = "live" if self.k >= self.facts.n_still else "still"
            return (
                f"towing (episode {self.episode}, {part}, tank t = "
                f"{self.tank_time():.2f} s)"
            )
        if self.state == FINISHED:
            return f"finished (episode {self.episode}, waiting for tank.end_episode)"
        if self.state == RETURNING:
            left = max(self.return_end - self.pacing.clock(), 0.0) * self.pacing.speedup
            return f"returning (carriage back in {left:.1f} tank s)"
        if self.state == ABORTED:
            return f"aborted (episode {self.episode}: {self.reason})"
        return "idle"

    def aborted_words(self) -> str:
        return (
            f"episode {self.episode} was aborted: {self.reason}; call "
            "tank.end_episode, then tank.start_episode"
        )
