"""A stand-in for the paper's towing tank: protocol T's server.

Fan et al. (2020), §2 and Fig. 2: one episode is one 40 s tow, the control cylinders
held still for the first 4 s, then a state inquiry and an action decision at 10 Hz;
the agent trains while the carriage returns during a two-minute pause. Protocol T of
``docs/tank_protocol.md``: :class:`TankEmulator` is the lab program's state
machine - idle, towing (still, then live), finished, returning, aborted - served by
:func:`serve` (``python -m jaxflow.tank --port P``) as ``tank.info``,
``tank.start_episode``, ``tank.step``, ``tank.end_episode`` and ``tank.stop``. The
tank owns the clock: ``tank.step`` returns at the next control tick (tank time runs
``speedup`` times faster than wall time), or at once with ``--lockstep``. A watchdog
zeroes the motors if the agent falls silent for three control intervals while live.
One client per tow: ``tank.start_episode`` leases the tow (a random ``lease`` string
beside ``episode``); a ``tank.step`` or ``tank.end_episode`` carrying another lease is
refused with a WRONG_STATE fault naming the owner's episode, and one carrying none is
served as the table of docs/tank_protocol.md has it. ``tank.stop`` is open to anyone.

The physics is :class:`jaxflow.tank.surrogate.TankSurrogate` by default, or the
project's CFD environment (:class:`jaxflow.tank.cfd.CfdBackend`; slow, imports JAX).
The other link's lab client is :mod:`jaxflow.tank.lab`.
"""

from __future__ import annotations

import dataclasses
import hmac
import json
import math
import os
import re
import secrets
import threading
import time
import xmlrpc.client

from jaxflow.tank import protocol, rpc
from jaxflow.tank.protocol import TankFacts, is_real
from jaxflow.tank.surrogate import DEFAULT_NOISE_STD, TankSurrogate

#: Control intervals of silence (while live) after which the watchdog stops the motors.
WATCHDOG_INTERVALS = 3
IDLE, TOWING, FINISHED, RETURNING, ABORTED = (
    "idle",
    "towing",
    "finished",
    "returning",
    "aborted",
)
#: The form of the leases this tank hands out (``secrets.token_hex(16)``).
LEASE_FORM = re.compile(r"[0-9a-f]{32}")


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


# -- protocol T: the tank's state machine --------------------------------------------


class TankEmulator:
    """The lab program's side of protocol T (``docs/tank_protocol.md``), in-process.

    ``backend`` advances the physics one control interval at a time (``reset()``,
    ``advance(x1, x2) -> dict`` with ``cd``, ``cl`` and ``samples``); by default a
    :class:`TankSurrogate` seeded with ``seed``. ``speedup`` scales tank time to wall
    time (control ticks, the carriage return and the watchdog); ``lockstep`` drops the
    ticks: each ``tank.step`` advances exactly one interval at once and the watchdog
    waits ``watchdog_s`` wall seconds instead. ``log`` is a path, a text file or None;
    ``log_steps`` adds one line per step.

    Methods named as on the wire (``tank_step`` is ``tank.step``) take positional
    arguments as XML-RPC delivers them and raise :func:`jaxflow.tank.rpc.fault` faults:
    BAD_ARGUMENT for a malformed call, WRONG_STATE naming the state (or the owner's
    episode, for a call with another tow's lease), ABORTED saying why. They return
    plain Python types only (XML-RPC cannot marshal numpy's). The lease is never
    logged: the log says only whether a call carried it.
    Episodes are numbered from 1; ``samples`` counts every DAQ sample of the tow,
    the still part included.
    """

    def __init__(
        self,
        facts: TankFacts | None = None,
        backend=None,
        *,
        seed: int = 0,
        noise_std: float = DEFAULT_NOISE_STD,
        speedup: float = 1.0,
        lockstep: bool = False,
        watchdog_s: float = 2.0,
        log=None,
        log_steps: bool = False,
        clock=time.monotonic,
    ):
        self.facts = TankFacts() if facts is None else facts
        if not isinstance(self.facts, TankFacts):
            raise ValueError(f"facts must be a TankFacts, got {type(facts).__name__}")
        for name, value in (("speedup", speedup), ("watchdog_s", watchdog_s)):
            if not (is_real(value) and math.isfinite(value) and value > 0):
                raise ValueError(f"{name} must be a finite number > 0, got {value!r}")
        self.backend = (
            TankSurrogate(self.facts, seed, noise_std=noise_std)
            if backend is None
            else backend
        )
        self.speedup = float(speedup)
        self.lockstep = bool(lockstep)
        self.log_steps = bool(log_steps)
        self._log = log if isinstance(log, EventLog) else EventLog(log)
        self._clock = clock
        self._interval_wall = self.facts.dt / self.speedup
        self.watchdog_limit_s = (
            float(watchdog_s)
            if self.lockstep
            else WATCHDOG_INTERVALS * self._interval_wall
        )
        # One lock for the whole state machine; the condition wakes steps that wait
        # for a tick, start_episode calls that wait for the carriage, on any change.
        self._cond = threading.Condition()
        self._state = IDLE
        self._episode = 0  # tows started; the first is episode 1
        self._motors = (0.0, 0.0)
        self._k = 0  # control intervals of this tow advanced so far
        self._records: list[dict] = []
        self._t0 = 0.0  # wall clock at the tow's start
        self._return_end = 0.0  # wall clock when the carriage is back
        self._last_seen = 0.0  # wall clock of the last tank.step arrival or answer
        self._live_wall: float | None = None  # wall clock when control went live
        self._pending = 0  # tank.step calls in progress (the agent is not silent)
        self._reason = ""
        self._lease: str | None = None  # the tow's lease, until tank.end_episode
        self._steps_leased = self._steps_bare = 0  # tank.step calls served, this tow
        self._closed = threading.Event()
        self._kick = threading.Event()  # wakes the monitor when a tow starts
        period = self._interval_wall / 10 if not self.lockstep else watchdog_s / 20
        self._monitor_period = min(max(period, 0.0005), 0.05)
        self._monitor = threading.Thread(
            target=self._run_monitor, name="tank-watchdog", daemon=True
        )
        self._monitor.start()

    # -- the wire methods -------------------------------------------------------------
    def methods(self) -> dict:
        """``{wire name: callable}``, for ``rpc.Server.register_function``."""
        return {
            "tank.info": self.tank_info,
            "tank.start_episode": self.tank_start_episode,
            "tank.step": self.tank_step,
            "tank.end_episode": self.tank_end_episode,
            "tank.stop": self.tank_stop,
        }

    def tank_info(self, *args) -> dict:
        """Static facts of the rig (protocol T ``tank.info``)."""
        self._no_arguments("tank.info", args)
        return self.facts.info()

    def tank_start_episode(self, *args) -> dict:
        """Start a tow; while the carriage returns, wait until it is back (that is
        where the agent's critic updates overlap the two-minute pause)."""
        self._no_arguments("tank.start_episode", args)
        with self._cond:
            self._refresh()
            # An aborted tow is refused like a finished one, not ended here: its
            # owner may not have seen the abort yet (it learns of it at its next
            # tank.step), and a start from anyone would silently end that tow;
            # the owner acknowledges it with tank.end_episode, as the fault says.
            while self._state == RETURNING:
                self._cond.wait(max(self._return_end - self._clock(), 0.0) + 1e-4)
                self._refresh()
            if self._state != IDLE:
                self._refuse(
                    protocol.WRONG_STATE,
                    "tank.start_episode",
                    # Not "call tank.end_episode": the tow may be another client's.
                    f"the tank is {self._state_words()}; the client that started the "
                    "tow ends it with tank.end_episode",
                )
            self._episode += 1
            self.backend.reset()
            self._k = 0
            self._records = []
            self._motors = (0.0, 0.0)
            self._t0 = self._last_seen = self._clock()
            self._live_wall = None
            self._reason = ""
            self._lease = secrets.token_hex(16)
            self._steps_leased = self._steps_bare = 0
            self._state = TOWING
            self._kick.set()
            self._log("start_episode", episode=self._episode, tank_t=0.0)
            if self.facts.n_still == 0:  # no still part: live from the first tick
                self._live_wall = self._t0
                self._log("live", episode=self._episode, tank_t=0.0)
            self._cond.notify_all()
            return {"episode": int(self._episode), "lease": self._lease}

    def tank_step(self, *args) -> dict:
        """Apply ``(a1, a2)``, wait for the next tick, return the interval just ended
        as ``{t, cd, cl, live, done}`` (protocol T ``tank.step``); ``(a1, a2,
        lease)`` from the tow's owner."""
        args, lease = protocol.split_lease(args, 2)
        with self._cond:
            now = self._refresh()
            if self._state in (IDLE, RETURNING):
                self._refuse(
                    protocol.WRONG_STATE,
                    "tank.step",
                    f"the tank is {self._state_words()}; call tank.start_episode first",
                )
            self._check_owner("tank.step", lease)
            if self._state == ABORTED:
                self._refuse(protocol.ABORTED, "tank.step", self._aborted_words())
            a1, a2 = self._check_action(args)
            if lease is None:
                self._steps_bare += 1
            else:
                self._steps_leased += 1
            if self._state == FINISHED:
                return self._after_tow()
            self._pending += 1
            self._last_seen = now
            try:
                record = (
                    self._step_lockstep(a1, a2)
                    if self.lockstep
                    else self._step_paced(a1, a2)
                )
                self._last_seen = self._clock()
            finally:
                self._pending -= 1
            if self.log_steps:
                self._log(
                    "step",
                    episode=self._episode,
                    tank_t=record["t"],
                    a=[a1, a2],
                    motors=list(self._motors),
                    cd=record["cd"],
                    cl=record["cl"],
                    live=record["live"],
                )
            return dict(record)

    def tank_end_episode(self, *args) -> dict:
        """Stop the motors, end the tow, start the carriage's return; ``(lease)``
        from the tow's owner."""
        args, lease = protocol.split_lease(args, 0)
        if args:
            self._refuse(
                protocol.BAD_ARGUMENT,
                "tank.end_episode",
                "takes no arguments, or the lease that tank.start_episode gave; got "
                f"{len(args)}",
            )
        with self._cond:
            now = self._refresh()
            if self._state in (IDLE, RETURNING):
                self._refuse(
                    protocol.WRONG_STATE,
                    "tank.end_episode",
                    f"the tank is {self._state_words()}; no tow to end",
                )
            self._check_owner("tank.end_episode", lease)
            return self._end_tow(now, leased=lease is not None)

    def tank_stop(self, *args) -> bool:
        """Emergency stop: motors to zero now, from any state; a running tow is
        aborted."""
        self._no_arguments("tank.stop", args)
        with self._cond:
            self._refresh()
            previous = self._state
            self._motors = (0.0, 0.0)
            if self._state == TOWING:
                self._abort("stopped by tank.stop (emergency stop)")
            self._log(
                "stop",
                episode=self._episode,
                state=previous,
                tank_t=self._tank_time(),
                motors=[0.0, 0.0],
            )
            self._cond.notify_all()
        return True

    # -- diagnostics ------------------------------------------------------------------
    @property
    def state(self) -> str:
        with self._cond:
            self._refresh()
            return self._state

    @property
    def motors(self) -> tuple[float, float]:
        with self._cond:
            return self._motors

    def close(self) -> None:
        """Stop the watchdog thread, zero the motors, close the log."""
        with self._cond:
            self._motors = (0.0, 0.0)
            if self._state == TOWING:
                self._abort("the emulator shut down")
            self._cond.notify_all()
        self._closed.set()
        self._kick.set()
        self._monitor.join(timeout=2.0)
        self._log("shutdown", episode=self._episode)
        self._log.close()

    # -- stepping ---------------------------------------------------------------------
    def _step_lockstep(self, a1: float, a2: float) -> dict:
        if self._k >= self.facts.n_still:
            self._motors = (a1, a2)
        return self._advance()

    def _step_paced(self, a1: float, a2: float) -> dict:
        # The interval in progress is k; the command takes effect for it (the lab
        # writes the motor voltages at once) and the answer comes at its end.
        k, episode = self._k, self._episode
        if k >= self.facts.n_still:
            self._motors = (a1, a2)
        deadline = self._tick_wall(k + 1)
        while self._state == TOWING and self._clock() < deadline:
            self._cond.wait(deadline - self._clock())
            self._refresh()
        if self._state == ABORTED:
            self._refuse(protocol.ABORTED, "tank.step", self._aborted_words())
        if self._episode != episode or self._state not in (TOWING, FINISHED):
            self._refuse(
                protocol.WRONG_STATE,
                "tank.step",
                f"the tow ended while this step waited; the tank is "
                f"{self._state_words()}",
            )
        if self._state == TOWING:
            self._catch_up(max(k + 1, self._tick_index(self._clock())))
        return self._records[k]

    def _advance(self) -> dict:
        """Advance the interval in progress with the motors as they are."""
        facts, k = self.facts, self._k
        live = k >= facts.n_still
        x1, x2 = self._motors if live else (0.0, 0.0)  # held still before live
        try:
            out = self.backend.advance(x1, x2)
        except Exception as err:  # noqa: BLE001 - the tow ends, the agent is told
            self._abort(f"the physics backend failed: {type(err).__name__}: {err}")
            self._refuse(protocol.ABORTED, "tank.step", self._aborted_words())
        self._k = k + 1
        record = protocol.step_reply(
            t=self._k / facts.control_hz,
            cd=out["cd"],
            cl=out["cl"],
            live=live,
            done=self._k >= facts.n_intervals,
        )
        self._records.append(record)
        if self._k == facts.n_still and self._live_wall is None:
            # Control goes live at the start of the next interval.
            self._live_wall = self._clock() if self.lockstep else self._tick_wall(k + 1)
            self._log("live", episode=self._episode, tank_t=record["t"])
        if record["done"]:
            self._state = FINISHED
            self._log(
                "tow_over",
                episode=self._episode,
                tank_t=record["t"],
                samples=self._samples(),
            )
            self._cond.notify_all()
        return record

    def _catch_up(self, k_target: int) -> None:
        """Paced mode: advance every interval that has ended by tick ``k_target``."""
        k_target = min(k_target, self.facts.n_intervals)
        while self._state == TOWING and self._k < k_target:
            self._advance()

    def _after_tow(self) -> dict:
        last = self._records[-1]
        return protocol.step_reply(
            t=self.facts.n_intervals / self.facts.control_hz,
            cd=last["cd"],
            cl=last["cl"],
            live=False,
            done=True,
        )

    def _end_tow(self, now: float, *, leased: bool = False) -> dict:
        if self._state == TOWING and not self.lockstep:
            self._catch_up(self._tick_index(now))
        self._motors = (0.0, 0.0)
        ended = self._state
        self._state = RETURNING
        self._lease = None  # the lease ends with its tow
        self._return_end = now + self.facts.reset_s / self.speedup
        samples = self._samples()
        self._log(
            "end_episode",
            episode=self._episode,
            state=ended,
            tank_t=self._k / self.facts.control_hz,
            samples=samples,
            reason=self._reason or None,
            leased=leased,
            steps_leased=self._steps_leased,
            steps_bare=self._steps_bare,
        )
        self._cond.notify_all()
        return {"episode": int(self._episode), "samples": int(samples)}

    # -- clock, watchdog --------------------------------------------------------------
    def _tick_wall(self, k: int) -> float:
        return self._t0 + k * self._interval_wall

    def _tick_index(self, now: float) -> int:
        return int(math.floor((now - self._t0) / self._interval_wall + 1e-9))

    def _tank_time(self) -> float | None:
        if self._state in (IDLE, RETURNING):
            return None
        if self.lockstep or self._state != TOWING:
            return float(self._k / self.facts.control_hz)
        return float(min((self._clock() - self._t0) * self.speedup, self.facts.tow_s))

    def _samples(self) -> int:
        return self._k * self.facts.n_daq

    def _refresh(self) -> float:
        """Bring the state up to the wall clock (call with the lock held): paced ticks
        that have passed, the end of the tow, the carriage's return."""
        now = self._clock()
        if self._state == TOWING and not self.lockstep:
            self._catch_up(self._tick_index(now))
        if self._state == RETURNING and now >= self._return_end:
            self._state = IDLE
            self._log("carriage_back", episode=self._episode)
            self._cond.notify_all()
        return now

    def _run_monitor(self) -> None:
        while not self._closed.is_set():
            # Fine-grained only while a tow or a return is on; idle, it sleeps
            # until start_episode kicks it.
            busy = self._state in (TOWING, RETURNING)
            self._kick.wait(self._monitor_period if busy else 0.25)
            self._kick.clear()
            with self._cond:
                try:
                    now = self._refresh()
                    self._watch(now)
                except xmlrpc.client.Fault:
                    pass  # the backend failed: the tow is aborted and logged
                except Exception as err:  # noqa: BLE001 - the watchdog must live on
                    self._log(
                        "fault",
                        method="watchdog",
                        code=protocol.INTERNAL,
                        message=f"{type(err).__name__}: {err}",
                    )

    def _watch(self, now: float) -> None:
        if self._state != TOWING or self._pending or self._live_wall is None:
            return
        if self._k < self.facts.n_still:
            return
        silence = now - max(self._last_seen, self._live_wall)
        if silence > self.watchdog_limit_s:
            what = (
                f"{self.watchdog_limit_s:.3g} s"
                if self.lockstep
                else f"{WATCHDOG_INTERVALS} control intervals = "
                f"{self.watchdog_limit_s:.3g} s at speedup {self.speedup:g}"
            )
            tank_t = self._tank_time()
            self._abort(
                f"watchdog: no tank.step for {silence:.3f} s of wall time while "
                f"live (limit {what}); motors zeroed at tank t = {tank_t:.2f} s"
            )
            self._log(
                "watchdog",
                episode=self._episode,
                tank_t=tank_t,
                silence_s=silence,
                limit_s=self.watchdog_limit_s,
                motors=[0.0, 0.0],
            )

    def _abort(self, reason: str) -> None:
        self._motors = (0.0, 0.0)
        self._state = ABORTED
        self._reason = reason
        self._cond.notify_all()

    # -- argument and state checks ----------------------------------------------------
    def _refuse(self, code: int, method: str, message: str):
        self._log(
            "fault", method=method, code=code, message=message, episode=self._episode
        )
        raise rpc.fault(code, f"{method}: {message}")

    def _no_arguments(self, method: str, args) -> None:
        if args:
            self._refuse(
                protocol.BAD_ARGUMENT,
                method,
                f"takes no arguments, got {len(args)}",
            )

    def _check_action(self, args) -> tuple[float, float]:
        try:
            return protocol.check_action(args)
        except protocol.PayloadError as err:
            self._refuse(
                protocol.BAD_ARGUMENT, "tank.step", f"{err}; {self._motor_words()}"
            )

    def _check_owner(self, method: str, lease: str | None) -> None:
        """One client per tow (protocol T): a call without a lease is served as
        the table has it; one with a lease must carry this tow's. Call with the lock
        held, in a state with a tow (towing, finished, aborted)."""
        if lease is None:
            return
        if not LEASE_FORM.fullmatch(lease):
            # Not a lease this tank hands out: a malformed call, not a rival client.
            self._refuse(
                protocol.BAD_ARGUMENT,
                method,
                "the last argument must be the lease that tank.start_episode "
                f"returned (32 hex digits), got a string of {len(lease)} characters",
            )
        if self._lease is None or not hmac.compare_digest(lease, self._lease):
            self._refuse(
                protocol.WRONG_STATE,
                method,
                f"tow {self._episode} belongs to another client: the lease given is "
                f"not the one tank.start_episode gave for it (the tank is "
                f"{self._state_words()}); it stays its owner's: start yours once it "
                "has ended",
            )

    def _motor_words(self) -> str:
        m1, m2 = self._motors
        return f"the motors keep the last valid command ({m1:g}, {m2:g})"

    def _state_words(self) -> str:
        if self._state == TOWING:
            part = "live" if self._k >= self.facts.n_still else "still"
            return (
                f"towing (episode {self._episode}, {part}, tank t = "
                f"{self._tank_time():.2f} s)"
            )
        if self._state == FINISHED:
            return f"finished (episode {self._episode}, waiting for tank.end_episode)"
        if self._state == RETURNING:
            left = max(self._return_end - self._clock(), 0.0) * self.speedup
            return f"returning (carriage back in {left:.1f} tank s)"
        if self._state == ABORTED:
            return f"aborted (episode {self._episode}: {self._reason})"
        return "idle"

    def _aborted_words(self) -> str:
        return (
            f"episode {self._episode} was aborted: {self._reason}; call "
            "tank.end_episode, then tank.start_episode"
        )


@dataclasses.dataclass
class Serving:
    """A running protocol T server (:func:`serve`)."""

    server: rpc.Server
    thread: threading.Thread
    emulator: TankEmulator

    @property
    def url(self) -> str:
        host, port = self.server.server_address[:2]
        return f"http://{host}:{port}/"

    def close(self) -> None:
        self.server.shutdown()
        self.server.server_close()
        self.emulator.close()
        self.thread.join(timeout=5.0)


def serve(
    emulator: TankEmulator,
    host: str = "127.0.0.1",
    port: int = 0,
    *,
    token: str | None = None,
) -> Serving:
    """Serve ``emulator`` on protocol T from a background thread (port 0: a free one);
    ``close()`` the result to stop."""
    server = rpc.Server(host, port, token=token)
    for name, method in emulator.methods().items():
        server.register_function(method, name)
    thread = threading.Thread(
        target=server.serve_forever,
        kwargs={"poll_interval": 0.1},
        daemon=True,
        name="tank-server",
    )
    thread.start()
    return Serving(server, thread, emulator)
