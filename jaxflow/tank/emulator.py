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
import math
import threading
import time

from jaxflow.tank import protocol, rpc
from jaxflow.tank.events import EventLog
from jaxflow.tank.pacing import Pacing
from jaxflow.tank.protocol import TankFacts, is_real
from jaxflow.tank.surrogate import DEFAULT_NOISE_STD, TankSurrogate
from jaxflow.tank.tow import ABORTED, FINISHED, IDLE, RETURNING, TOWING, Tow
from jaxflow.tank.watchdog import Watchdog

# -- protocol T: the tank's wire methods ---------------------------------------------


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

    The pieces: ``tow`` (:class:`jaxflow.tank.tow.Tow`, the state machine and its
    lock), ``pacing`` (:class:`jaxflow.tank.pacing.Pacing`, the clock), the watchdog
    thread (:class:`jaxflow.tank.watchdog.Watchdog`) and ``log``
    (:class:`jaxflow.tank.events.EventLog`).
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
        self.pacing = Pacing(
            self.facts,
            speedup=speedup,
            lockstep=lockstep,
            watchdog_s=watchdog_s,
            clock=clock,
        )
        self.speedup = self.pacing.speedup
        self.lockstep = self.pacing.lockstep
        self.watchdog_limit_s = self.pacing.watchdog_limit_s
        self.log_steps = bool(log_steps)
        self.log = log if isinstance(log, EventLog) else EventLog(log)
        self.tow = Tow(self.facts, self.backend, self.pacing, self.log)
        self._watchdog = Watchdog(self.tow, self.pacing)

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
        tow = self.tow
        with tow.cond:
            tow.refresh()
            # An aborted tow is refused like a finished one, not ended here: its
            # owner may not have seen the abort yet (it learns of it at its next
            # tank.step), and a start from anyone would silently end that tow;
            # the owner acknowledges it with tank.end_episode, as the fault says.
            while tow.state == RETURNING:
                tow.cond.wait(max(tow.return_end - self.pacing.clock(), 0.0) + 1e-4)
                tow.refresh()
            if tow.state != IDLE:
                tow.refuse(
                    protocol.WRONG_STATE,
                    "tank.start_episode",
                    # Not "call tank.end_episode": the tow may be another client's.
                    f"the tank is {tow.state_words()}; the client that started the "
                    "tow ends it with tank.end_episode",
                )
            started = tow.start()
            self._watchdog.kick()
            return started

    def tank_step(self, *args) -> dict:
        """Apply ``(a1, a2)``, wait for the next tick, return the interval just ended
        as ``{t, cd, cl, live, done}`` (protocol T ``tank.step``); ``(a1, a2,
        lease)`` from the tow's owner."""
        args, lease = protocol.split_lease(args, 2)
        tow = self.tow
        with tow.cond:
            now = tow.refresh()
            if tow.state in (IDLE, RETURNING):
                tow.refuse(
                    protocol.WRONG_STATE,
                    "tank.step",
                    f"the tank is {tow.state_words()}; call tank.start_episode first",
                )
            tow.check_owner("tank.step", lease)
            if tow.state == ABORTED:
                tow.refuse(protocol.ABORTED, "tank.step", tow.aborted_words())
            a1, a2 = self._check_action(args)
            if lease is None:
                tow.steps_bare += 1
            else:
                tow.steps_leased += 1
            if tow.state == FINISHED:
                return tow.after_tow()
            tow.pending += 1
            tow.last_seen = now
            try:
                record = tow.step(a1, a2)
                tow.last_seen = self.pacing.clock()
            finally:
                tow.pending -= 1
            if self.log_steps:
                self.log(
                    "step",
                    episode=tow.episode,
                    tank_t=record["t"],
                    a=[a1, a2],
                    motors=list(tow.motors),
                    cd=record["cd"],
                    cl=record["cl"],
                    live=record["live"],
                )
            return dict(record)

    def tank_end_episode(self, *args) -> dict:
        """Stop the motors, end the tow, start the carriage's return; ``(lease)``
        from the tow's owner."""
        args, lease = protocol.split_lease(args, 0)
        tow = self.tow
        if args:
            tow.refuse(
                protocol.BAD_ARGUMENT,
                "tank.end_episode",
                "takes no arguments, or the lease that tank.start_episode gave; got "
                f"{len(args)}",
            )
        with tow.cond:
            now = tow.refresh()
            if tow.state in (IDLE, RETURNING):
                tow.refuse(
                    protocol.WRONG_STATE,
                    "tank.end_episode",
                    f"the tank is {tow.state_words()}; no tow to end",
                )
            tow.check_owner("tank.end_episode", lease)
            return tow.end(now, leased=lease is not None)

    def tank_stop(self, *args) -> bool:
        """Emergency stop: motors to zero now, from any state; a running tow is
        aborted."""
        self._no_arguments("tank.stop", args)
        tow = self.tow
        with tow.cond:
            tow.refresh()
            previous = tow.state
            tow.motors = (0.0, 0.0)
            if tow.state == TOWING:
                tow.abort("stopped by tank.stop (emergency stop)")
            self.log(
                "stop",
                episode=tow.episode,
                state=previous,
                tank_t=tow.tank_time(),
                motors=[0.0, 0.0],
            )
            tow.cond.notify_all()
        return True

    # -- diagnostics ------------------------------------------------------------------
    @property
    def state(self) -> str:
        with self.tow.cond:
            self.tow.refresh()
            return self.tow.state

    @property
    def motors(self) -> tuple[float, float]:
        with self.tow.cond:
            return self.tow.motors

    def close(self) -> None:
        """Stop the watchdog thread, zero the motors, close the log."""
        tow = self.tow
        with tow.cond:
            tow.motors = (0.0, 0.0)
            if tow.state == TOWING:
                tow.abort("the emulator shut down")
            tow.cond.notify_all()
        self._watchdog.close()
        self.log("shutdown", episode=tow.episode)
        self.log.close()

    # -- argument checks --------------------------------------------------------------
    def _no_arguments(self, method: str, args) -> None:
        if args:
            self.tow.refuse(
                protocol.BAD_ARGUMENT,
                method,
                f"takes no arguments, got {len(args)}",
            )

    def _check_action(self, args) -> tuple[float, float]:
        try:
            return protocol.check_action(args)
        except protocol.PayloadError as err:
            self.tow.refuse(
                protocol.BAD_ARGUMENT, "tank.step", f"{err}; {self.tow.motor_words()}"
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
