"""A stand-in for the paper's towing tank, on both of its XML-RPC links.

Fan et al. (2020), §2 and Fig. 2: one episode is one 40 s tow, the control cylinders
held still for the first 4 s, then a state inquiry and an action decision at 10 Hz;
the agent trains while the carriage returns during a two-minute pause. The links are
specified in ``shared/TANK_PROTOCOL.md``:

* **protocol T** (the tank serves): :class:`TankEmulator` is the lab program's state
  machine - idle, towing (still, then live), finished, returning, aborted - served by
  ``python -m jaxflow.envs.tank_emulator --port P`` as ``tank.info``,
  ``tank.start_episode``, ``tank.step``, ``tank.end_episode`` and ``tank.stop``. The
  tank owns the clock: ``tank.step`` returns at the next control tick (tank time runs
  ``speedup`` times faster than wall time), or at once with ``--lockstep``. A watchdog
  zeroes the motors if the agent falls silent for three control intervals while live.
* **protocol A** (the agent serves): :func:`drive_agent` plays the paper's lab client,
  ``python -m jaxflow.envs.tank_emulator --drive-agent URL --episodes N``, sending raw
  sensor volts (or the simulation client's ``"Cl_Cd"`` strings) to an agent server and
  applying the actions it returns. Unlike the published client, a fault or a malformed
  reply stops the run with an error instead of silently applying zero rotation.

The physics is :class:`jaxflow.envs.tank_surrogate.TankSurrogate` by default, or the
project's CFD environment (``--backend cfd``; slow, and the only path that imports JAX).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import signal
import sys
import threading
import time
import xmlrpc.client
from decimal import Decimal
from numbers import Real

import numpy as np

from jaxflow import rpc
from jaxflow.envs.tank_surrogate import (
    DEFAULT_NOISE_STD,
    TankFacts,
    TankSurrogate,
    coefficients_to_volts,
    example_calibration,
    load_calibration,
)

#: Control intervals of silence (while live) after which the watchdog stops the motors.
WATCHDOG_INTERVALS = 3
IDLE, TOWING, FINISHED, RETURNING, ABORTED = (
    "idle",
    "towing",
    "finished",
    "returning",
    "aborted",
)


def _is_real(x) -> bool:
    # bool is an int to Python, but True is not a rotation rate.
    return isinstance(x, Real) and not isinstance(x, bool)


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
    """The lab program's side of protocol T (``shared/TANK_PROTOCOL.md``), in-process.

    ``backend`` advances the physics one control interval at a time (``reset()``,
    ``advance(x1, x2) -> dict`` with ``cd``, ``cl`` and ``samples``); by default a
    :class:`TankSurrogate` seeded with ``seed``. ``speedup`` scales tank time to wall
    time (control ticks, the carriage return and the watchdog); ``lockstep`` drops the
    ticks: each ``tank.step`` advances exactly one interval at once and the watchdog
    waits ``watchdog_s`` wall seconds instead. ``log`` is a path, a text file or None;
    ``log_steps`` adds one line per step.

    Methods named as on the wire (``tank_step`` is ``tank.step``) take positional
    arguments as XML-RPC delivers them and raise :func:`jaxflow.rpc.fault` faults:
    BAD_ARGUMENT for a malformed call, WRONG_STATE naming the state, ABORTED saying
    why. They return plain Python types only (XML-RPC cannot marshal numpy's).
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
            if not (_is_real(value) and math.isfinite(value) and value > 0):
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
            now = self._refresh()
            if self._state == ABORTED:
                # The aborted tow still has to end and the carriage to come back.
                self._end_tow(now, implicit=True)
            while self._state == RETURNING:
                self._cond.wait(max(self._return_end - self._clock(), 0.0) + 1e-4)
                self._refresh()
            if self._state != IDLE:
                self._refuse(
                    rpc.WRONG_STATE,
                    "tank.start_episode",
                    f"the tank is {self._state_words()}; call tank.end_episode first",
                )
            self._episode += 1
            self.backend.reset()
            self._k = 0
            self._records = []
            self._motors = (0.0, 0.0)
            self._t0 = self._last_seen = self._clock()
            self._live_wall = None
            self._reason = ""
            self._state = TOWING
            self._kick.set()
            self._log("start_episode", episode=self._episode, tank_t=0.0)
            if self.facts.n_still == 0:  # no still part: live from the first tick
                self._live_wall = self._t0
                self._log("live", episode=self._episode, tank_t=0.0)
            self._cond.notify_all()
            return {"episode": int(self._episode)}

    def tank_step(self, *args) -> dict:
        """Apply ``(a1, a2)``, wait for the next tick, return the interval just ended
        as ``{t, cd, cl, live, done}`` (protocol T ``tank.step``)."""
        with self._cond:
            now = self._refresh()
            if self._state in (IDLE, RETURNING):
                self._refuse(
                    rpc.WRONG_STATE,
                    "tank.step",
                    f"the tank is {self._state_words()}; call tank.start_episode first",
                )
            if self._state == ABORTED:
                self._refuse(rpc.ABORTED, "tank.step", self._aborted_words())
            a1, a2 = self._check_action(args)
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
        """Stop the motors, end the tow, start the carriage's return."""
        self._no_arguments("tank.end_episode", args)
        with self._cond:
            now = self._refresh()
            if self._state in (IDLE, RETURNING):
                self._refuse(
                    rpc.WRONG_STATE,
                    "tank.end_episode",
                    f"the tank is {self._state_words()}; no tow to end",
                )
            return self._end_tow(now, implicit=False)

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
            self._refuse(rpc.ABORTED, "tank.step", self._aborted_words())
        if self._episode != episode or self._state not in (TOWING, FINISHED):
            self._refuse(
                rpc.WRONG_STATE,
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
            self._refuse(rpc.ABORTED, "tank.step", self._aborted_words())
        self._k = k + 1
        record = {
            "t": float(self._k / facts.control_hz),
            "cd": float(out["cd"]),
            "cl": float(out["cl"]),
            "live": bool(live),
            "done": bool(self._k >= facts.n_intervals),
        }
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
        return {
            "t": float(self.facts.n_intervals / self.facts.control_hz),
            "cd": last["cd"],
            "cl": last["cl"],
            "live": False,
            "done": True,
        }

    def _end_tow(self, now: float, *, implicit: bool) -> dict:
        if self._state == TOWING and not self.lockstep:
            self._catch_up(self._tick_index(now))
        self._motors = (0.0, 0.0)
        ended = self._state
        self._state = RETURNING
        self._return_end = now + self.facts.reset_s / self.speedup
        samples = self._samples()
        self._log(
            "end_episode",
            episode=self._episode,
            state=ended,
            tank_t=self._k / self.facts.control_hz,
            samples=samples,
            implicit=implicit,
            reason=self._reason or None,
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
                        code=rpc.INTERNAL,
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
                rpc.BAD_ARGUMENT,
                method,
                f"takes no arguments, got {len(args)}",
            )

    def _check_action(self, args) -> tuple[float, float]:
        if len(args) != 2:
            self._refuse(
                rpc.BAD_ARGUMENT,
                "tank.step",
                f"takes two arguments (a1, a2), got {len(args)}; {self._motor_words()}",
            )
        for name, a in zip(("a1", "a2"), args, strict=True):
            ok = _is_real(a) and math.isfinite(a) and -1 <= a <= 1
            if not ok:
                shown = repr(a) if _is_real(a) else type(a).__name__
                self._refuse(
                    rpc.BAD_ARGUMENT,
                    "tank.step",
                    f"{name} must be a finite number in [-1, 1] (eps / eps_max), got "
                    f"{shown[:40]}; {self._motor_words()}",
                )
        return float(args[0]), float(args[1])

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


# -- the CFD backend -----------------------------------------------------------------


class CfdBackend:
    """The project's simulated three-cylinder flow behind the tank interface.

    One environment step (16 solver steps, 0.12 D/U) per control interval, from the
    cached developed wake at every ``reset``; ``eps = a min(eps_max of the env,
    max_rotation)`` as :meth:`CylinderEnv.rotation_rates` sets it. The interval's
    (Cd, Cl) are repeated over the ``n_daq`` samples, plus the same per-sample noise as
    the surrogate. Imports JAX.
    """

    def __init__(
        self,
        facts: TankFacts,
        seed: int = 0,
        *,
        noise_std: float = DEFAULT_NOISE_STD,
        preset: str = "paper",
        cells_per_d: int = 24,
    ):
        import jax
        import jax.numpy as jnp

        from jaxflow.config import PRESETS
        from jaxflow.envs.cylinders import CylinderTask, make_cylinder_env

        if preset not in ("paper", "published_code"):
            raise ValueError(
                f"preset must be 'paper' or 'published_code', got {preset!r}"
            )
        flow = PRESETS[preset](cells_per_d=cells_per_d)
        self.env = make_cylinder_env(CylinderTask(flow=flow), progress=False)
        self.params = self.env.default_params
        self.eps_max = float(min(self.params.eps_max, flow.max_rotation))
        self.facts = facts
        self.noise_std = float(noise_std)
        self._jnp = jnp
        self._step = jax.jit(self.env.step)
        self._key = jax.random.PRNGKey(seed)
        self._split = jax.random.split
        self._rng = np.random.default_rng(seed)
        self.reset()

    def reset(self) -> None:
        self._key, key = self._split(self._key)
        _, self._state = self.env.reset(key, self.params)

    def advance(self, x1: float, x2: float) -> dict:
        self._key, key = self._split(self._key)
        action = self._jnp.asarray([x1, x2], self._jnp.float32)
        _, self._state, _, _, _, info = self._step(
            key, self._state, action, self.params
        )
        if bool(info["blew_up"]):
            raise RuntimeError("the CFD flow blew up during the tow")
        clean = np.tile([float(info["cd"]), float(info["cl"])], (self.facts.n_daq, 1))
        std = self.noise_std * math.sqrt(self.facts.n_daq)
        samples = clean + std * self._rng.standard_normal(clean.shape)
        mean = samples.mean(axis=0)
        return {
            "cd": float(mean[0]),
            "cl": float(mean[1]),
            "samples": samples,
            "cd_clean": float(clean[0, 0]),
            "cl_clean": float(clean[0, 1]),
            "clean": clean,
        }


# -- protocol A: the lab client ------------------------------------------------------


class AgentError(RuntimeError):
    """The agent server faulted or answered something malformed: the tow stops (the
    published client applied zero rotation instead, silently)."""


def java_double_str(x: float) -> str:
    """``x`` as Java's ``Double.toString`` prints it, as the published simulation
    client sends states: the shortest digits that round-trip, decimal notation for
    1e-3 <= |x| < 1e7 (``"0.123"``, ``"100.0"``), else ``"1.2E-4"``, ``"1.0E7"``."""
    x = float(x)
    if math.isnan(x):
        return "NaN"
    if math.isinf(x):
        return "Infinity" if x > 0 else "-Infinity"
    sign = "-" if math.copysign(1.0, x) < 0 else ""
    if x == 0:
        return sign + "0.0"
    # repr gives the shortest round-tripping digits (as Java does since JDK 19).
    digits_t, exp = Decimal(repr(abs(x))).normalize().as_tuple()[1:]
    digits = "".join(map(str, digits_t))
    point = len(digits) + exp  # value = 0.DIGITS x 10^point
    if 1e-3 <= abs(x) < 1e7:
        if point <= 0:
            return f"{sign}0.{'0' * -point}{digits}"
        whole = digits[:point].ljust(point, "0")
        frac = digits[point:] or "0"
        return f"{sign}{whole}.{frac}"
    return f"{sign}{digits[0]}.{digits[1:] or '0'}E{point - 1}"


def _parse_action(reply, mode: str, where: str) -> tuple[float, float]:
    """The agent's ``[a1, a2]`` (voltage mode) or ``"a1_a2"`` (string mode), checked:
    two finite numbers in [-1, 1], or AgentError naming what is wrong."""
    if mode == "string":
        if not isinstance(reply, str):
            raise AgentError(
                f"{where}: expected a string 'a1_a2', got {type(reply).__name__}"
            )
        parts = reply.split("_")
        if len(parts) != 2:
            raise AgentError(f"{where}: expected 'a1_a2', got {reply[:80]!r}")
        try:
            values = [float(p) for p in parts]
        except ValueError:
            raise AgentError(
                f"{where}: 'a1_a2' must hold two numbers, got {reply[:80]!r}"
            ) from None
    else:
        if not isinstance(reply, list | tuple) or len(reply) != 2:
            raise AgentError(
                f"{where}: expected a list [a1, a2], got {str(reply)[:80]}"
            )
        if not all(_is_real(v) for v in reply):
            raise AgentError(f"{where}: [a1, a2] must be numbers, got {reply!r:.80}")
        values = [float(v) for v in reply]
    for name, v in zip(("a1", "a2"), values, strict=True):
        if not (math.isfinite(v) and -1.0 <= v <= 1.0):
            raise AgentError(
                f"{where}: {name} = {v!r} is not a finite number in [-1, 1]"
            )
    return values[0], values[1]


def _call(proxy, method: str, *args, where: str, wait_s: float = 0.0):
    """One call; refused connections are retried for ``wait_s`` seconds (a lab
    client started beside its agent server waits while the server compiles)."""
    deadline = time.monotonic() + wait_s
    while True:
        try:
            return getattr(proxy, method)(*args)
        except ConnectionRefusedError as err:
            if time.monotonic() >= deadline:
                raise AgentError(f"{where}: calling {method} failed: {err}") from None
            time.sleep(0.25)
        except xmlrpc.client.Fault as err:
            raise AgentError(
                f"{where}: the agent faulted on {method} (code {err.faultCode}): "
                f"{err.faultString}"
            ) from None
        except (OSError, xmlrpc.client.ProtocolError) as err:
            raise AgentError(f"{where}: calling {method} failed: {err}") from None


def _expect_true(reply, method: str, where: str) -> None:
    if reply is not True:
        raise AgentError(
            f"{where}: the agent answered {reply!r:.80} to {method}, expected true"
        )


def drive_agent(
    url: str,
    episodes: int,
    *,
    mode: str = "voltage",
    calibration: np.ndarray | None = None,
    updates: int = 1000,
    eval_every: int = 0,
    speedup: float = 1.0,
    lockstep: bool = False,
    facts: TankFacts | None = None,
    seed: int = 0,
    noise_std: float = DEFAULT_NOISE_STD,
    resume_from: int | None = None,
    token: str | None = None,
    timeout: float = 600.0,
    log=None,
    on_episode=None,
) -> list[dict]:
    """Play the paper's lab client against a protocol A agent server at ``url``.

    As the published client does: ``init(-1)`` (or ``init(resume_from)``) once; per
    episode ``start_episode(tare)`` (voltage mode: 6 n raw volts with the carriage at
    rest; string mode: -1), the still part without calls, then per live interval
    ``request_stochastic_action(payload)`` (the interval's 6 n raw volts, channel-
    major, or ``"Cl_Cd"`` in Java's number format) and the returned action applied to
    the next interval; then ``train(updates)`` and ``save(0)``. Every ``eval_every``
    training episodes, one deterministic episode (``request_deterministic_action``),
    then ``save_eval(episode, 0)``, ``episode`` being the number of the training
    episode it follows (episodes count from 1, or on from ``resume_from``). Between
    tows the carriage returns for ``facts.reset_s / speedup`` wall seconds;
    ``lockstep`` drops the 10 Hz pacing.

    The physics is a :class:`TankSurrogate`; ``calibration`` (default
    :func:`example_calibration`) must match the agent's. Returns one dict per episode:
    ``episode``, ``kind`` ("train" or "eval"), ``steps``, ``cd``, ``cl`` (means of the
    measured live intervals), ``cd_clean``, ``cl_clean`` (without noise), ``return``
    (the case-I return, sum of ``-sgn(Cd) Cd^2 - 0.1 Cl^2`` of the noiseless forces),
    ``late`` (intervals whose answer came after the next tick) and ``wall`` (s).
    Raises AgentError if the agent faults or answers something malformed.
    """
    facts = TankFacts() if facts is None else facts
    if mode not in ("voltage", "string"):
        raise ValueError(f"mode must be 'voltage' or 'string', got {mode!r}")
    for name, value in (
        ("episodes", episodes),
        ("updates", updates),
        ("eval_every", eval_every),
    ):
        if isinstance(value, bool) or not isinstance(value, int) or value < 0:
            raise ValueError(f"{name} must be an integer >= 0, got {value!r}")
    if not (_is_real(speedup) and math.isfinite(speedup) and speedup > 0):
        raise ValueError(f"speedup must be a finite number > 0, got {speedup!r}")
    cal = example_calibration() if calibration is None else np.asarray(calibration)
    coefficients_to_volts(np.zeros((1, 2)), cal, facts)  # a bad matrix fails here
    events = log if isinstance(log, EventLog) else EventLog(log)
    tank = TankSurrogate(facts, seed, noise_std=noise_std)
    sensor_rng = np.random.default_rng([seed, 1])
    # The sensor's zero: a fixed offset per sensor, drifting a little between tows,
    # which is why the lab tares at rest before every tow.
    offset0 = sensor_rng.uniform(-0.5, 0.5, 6)
    proxy = rpc.connect(url, token=token, timeout=timeout)
    interval_wall = 0.0 if lockstep else facts.dt / speedup
    results: list[dict] = []

    start = -1 if resume_from is None else int(resume_from)
    # A lab client started beside its agent server waits for it to listen (the
    # server compiles its programs first); any other failure is final.
    resumed = _call(proxy, "init", start, where="init", wait_s=min(timeout, 60.0))
    if not isinstance(resumed, bool) or (resume_from is not None and not resumed):
        raise AgentError(
            f"init({start}): the agent answered {resumed!r:.80}; expected "
            + ("true (checkpoint restored)" if resume_from is not None else "a bool")
        )
    events("init", k=start, restored=resumed)

    def one_episode(index: int, deterministic: bool) -> dict:
        kind = "eval" if deterministic else "train"
        where = f"{kind} episode {index}"
        method = (
            "request_deterministic_action"
            if deterministic
            else "request_stochastic_action"
        )
        tank.reset()
        offset = offset0 + sensor_rng.normal(0.0, 0.005, 6)
        if mode == "voltage":
            rest = np.zeros((facts.n_daq, 2))
            tare = coefficients_to_volts(rest, cal, facts, offset)
        else:
            tare = -1
        t_start = time.monotonic()
        _expect_true(
            _call(proxy, "start_episode", tare, where=where), "start_episode", where
        )
        events("start_episode", episode=index, kind=kind)
        t0 = time.monotonic()
        command = (0.0, 0.0)
        cds, cls, clean, late = [], [], [], 0
        for k in range(facts.n_intervals):
            live = k >= facts.n_still
            out = tank.advance(*command) if live else tank.advance(0.0, 0.0)
            if live:
                if mode == "voltage":
                    payload = coefficients_to_volts(out["samples"], cal, facts, offset)
                else:
                    payload = (
                        f"{java_double_str(out['cl'])}_{java_double_str(out['cd'])}"
                    )
                at = f"{where}, t = {out['t']:.1f} s"
                reply = _call(proxy, method, payload, where=at)
                command = _parse_action(reply, mode, f"{at}: {method}")
                cds.append(out["cd"])
                cls.append(out["cl"])
                clean.append((out["cd_clean"], out["cl_clean"]))
            if interval_wall:
                wait = t0 + (k + 1) * interval_wall - time.monotonic()
                if wait > 0:
                    time.sleep(wait)
                elif live:
                    late += 1
        clean_arr = np.asarray(clean)
        cd_c, cl_c = clean_arr[:, 0], clean_arr[:, 1]
        ret = float(np.sum(-np.sign(cd_c) * cd_c**2 - 0.1 * cl_c**2))
        if deterministic:
            _expect_true(
                _call(proxy, "save_eval", index, 0, where=where), "save_eval", where
            )
        else:
            _expect_true(_call(proxy, "train", updates, where=where), "train", where)
            _expect_true(_call(proxy, "save", 0, where=where), "save", where)
        result = {
            "episode": index,
            "kind": kind,
            "steps": len(cds),
            "cd": float(np.mean(cds)),
            "cl": float(np.mean(cls)),
            "cd_clean": float(cd_c.mean()),
            "cl_clean": float(cl_c.mean()),
            "return": ret,
            "late": late,
            "wall": time.monotonic() - t_start,
        }
        events("end_episode", **result)
        if on_episode is not None:
            on_episode(result)
        return result

    first = True
    try:
        # Numbered as the agent counts its episodes: from 1, or on from the
        # checkpoint resumed; an evaluation carries the number of the training
        # episode it follows.
        done_before = 0 if resume_from is None else int(resume_from)
        for i in range(episodes):
            episode = done_before + i + 1
            plan = [False]
            if eval_every and (i + 1) % eval_every == 0:
                plan.append(True)
            for deterministic in plan:
                if not first:
                    # The carriage returns; the agent trains meanwhile (its next
                    # start_episode waits for the updates to finish).
                    time.sleep(facts.reset_s / speedup)
                first = False
                results.append(one_episode(episode, deterministic))
    except AgentError as err:
        events("fault", message=str(err))
        raise
    finally:
        if not isinstance(log, EventLog):
            events.close()
    return results


# -- command line --------------------------------------------------------------------

#: The coarsest grid of the cfd backend: a control cylinder (d = D/8) spans one cell
#: (the experiments' ``--cells-per-d`` floor).
MIN_CELLS_PER_D = 8
#: The cfd backend's presets: ``jaxflow.envs.cylinders.PRESETS``, written here so
#: that the surrogate path never imports JAX (a test holds them equal).
CFD_PRESETS = ("paper", "published_code")
#: Options of the drive mode only (refused without ``--drive-agent``).
DRIVE_ONLY = ("episodes", "calibration", "restore", "eval_every", "json")


class _HelpFormatter(
    argparse.RawDescriptionHelpFormatter, argparse.ArgumentDefaultsHelpFormatter
):
    """The description as written, and every set default (unless the help says it)."""

    def _get_help_string(self, action):
        text = action.help or ""
        if (
            "default" in text
            or action.default is None
            or action.default is argparse.SUPPRESS
            or action.default is False
        ):
            return text
        return super()._get_help_string(action)


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m jaxflow.envs.tank_emulator",
        description=(
            "Emulate the paper's towing tank: serve protocol T (default), or drive\n"
            "a protocol A agent server as the lab client does (--drive-agent URL).\n"
            "See shared/TANK_PROTOCOL.md.\n\n"
            "    python -m jaxflow.envs.tank_emulator --port 8100 --speedup 20\n"
            "    python -m jaxflow.envs.tank_emulator --lockstep \\\n"
            "        --drive-agent http://127.0.0.1:8000/ --episodes 3\n\n"
            "The emulator writes no run folder: --log PATH appends its JSON-lines\n"
            "events to PATH (its folder must exist); the drive mode prints one\n"
            "JSON line per episode (--no-progress: none), --json PATH writes them."
        ),
        formatter_class=_HelpFormatter,
    )
    p.add_argument(
        "--host",
        default="127.0.0.1",
        help="address to bind (others than loopback need --token)",
    )
    p.add_argument(
        "--port",
        type=int,
        default=8001,
        help="port (beside protocol A's 8000; 0: pick a free one)",
    )
    p.add_argument(
        "--token",
        default=None,
        help="shared token (HTTP basic-auth password; default $JAXFLOW_TOKEN)",
    )
    p.add_argument(
        "--speedup",
        type=float,
        default=1.0,
        help="tank time runs S times faster than wall time; with --lockstep it "
        "scales only the carriage return",
    )
    p.add_argument(
        "--lockstep",
        action="store_true",
        help="no real-time pacing: each step advances one interval at once (drive "
        "mode: no waiting between intervals)",
    )
    p.add_argument(
        "--watchdog-s",
        type=float,
        default=2.0,
        help="with --lockstep: wall seconds of silence before the watchdog stops "
        "the motors",
    )
    p.add_argument(
        "--reset-s",
        type=float,
        default=None,
        help="carriage return pause, tank seconds (default 120; 0 with --lockstep)",
    )
    p.add_argument(
        "--tow-s",
        type=float,
        default=40.0,
        help="whole tow, still part included, tank seconds",
    )
    p.add_argument(
        "--still-s",
        type=float,
        default=4.0,
        help="cylinders held still at the start, tank seconds",
    )
    p.add_argument("--seed", type=int, default=0, help="surrogate seed (default 0)")
    p.add_argument(
        "--sensor-noise",
        type=float,
        default=DEFAULT_NOISE_STD,
        help="std of the 10 Hz averages' noise (the published Kalman filter's "
        "R = 11 is 3.32)",
    )
    p.add_argument(
        "--backend",
        choices=("surrogate", "cfd"),
        default="surrogate",
        help="physics: the fast surrogate or the CFD environment (slow, imports "
        "JAX; use with --lockstep)",
    )
    p.add_argument(
        "--preset",
        choices=CFD_PRESETS,
        default="paper",
        help="flow preset of the cfd backend",
    )
    p.add_argument(
        "--cells-per-d",
        type=int,
        default=24,
        metavar="N",
        help=f"grid resolution of the cfd backend (>= {MIN_CELLS_PER_D})",
    )
    p.add_argument(
        "--log",
        default=None,
        metavar="PATH",
        help="JSON-lines event log, appended to (its folder must exist)",
    )
    p.add_argument("--log-steps", action="store_true", help="log every tank.step too")
    a = p.add_argument_group("protocol A (drive an agent server)")
    a.add_argument(
        "--drive-agent",
        metavar="URL",
        default=None,
        help="play the lab client against the agent server at URL",
    )
    a.add_argument("--episodes", type=int, default=None, help="training episodes")
    a.add_argument(
        "--mode",
        choices=("voltage", "string"),
        default="voltage",
        help="payload: 6n raw volts (the tank client) or 'Cl_Cd' strings (the "
        "simulation client)",
    )
    a.add_argument(
        "--calibration",
        default=None,
        help="6x6 calibration matrix file (default: the example one)",
    )
    a.add_argument(
        "--updates", type=int, default=1000, help="train(N) per episode"
    )
    a.add_argument(
        "--eval-every",
        type=int,
        default=None,
        metavar="K",
        help="a deterministic episode every K training episodes (default: none)",
    )
    a.add_argument(
        "--restore",
        type=int,
        default=None,
        metavar="K",
        help="start with init(K): the agent restores its checkpoint K (default: "
        "init(-1), a fresh agent)",
    )
    a.add_argument(
        "--timeout",
        type=float,
        default=600.0,
        help="seconds to wait for any one agent call",
    )
    a.add_argument(
        "--json",
        default=None,
        metavar="PATH",
        help="also write the episodes' results to PATH",
    )
    a.add_argument(
        "--no-progress",
        action="store_true",
        help="no JSON line per episode on stdout",
    )
    return p


def _facts_from(args, p) -> TankFacts:
    reset = args.reset_s
    if reset is None:
        reset = 0.0 if args.lockstep else 120.0
    try:
        return TankFacts(still_s=args.still_s, tow_s=args.tow_s, reset_s=reset)
    except ValueError as err:
        p.error(f"--still-s, --tow-s, --reset-s: {err}")


def _check_file(p, flag: str, path) -> None:
    """An output file: not a folder, in an existing writable folder."""
    if path is None:
        return
    if not str(path).strip():
        p.error(f"{flag}: an empty path")
    path = os.path.abspath(path)
    folder = os.path.dirname(path)
    if os.path.isdir(path):
        p.error(f"{flag} {path} is a directory; give a file name")
    if not os.path.isdir(folder):
        p.error(f"{flag} {path}: folder {folder} does not exist")
    if not os.access(folder, os.W_OK) or (
        os.path.exists(path) and not os.access(path, os.W_OK)
    ):
        p.error(f"{flag} {path} is not writable")


def _check_options(args, p) -> None:
    for name in ("speedup", "watchdog_s", "timeout"):
        v = getattr(args, name)
        if not (math.isfinite(v) and v > 0):
            p.error(f"--{name.replace('_', '-')} must be a finite number > 0, got {v}")
    if not (math.isfinite(args.sensor_noise) and args.sensor_noise >= 0):
        p.error(f"--sensor-noise must be a finite number >= 0, got {args.sensor_noise}")
    if not 0 <= args.port <= 65535:
        p.error(f"--port must be in 0..65535, got {args.port}")
    if args.cells_per_d < MIN_CELLS_PER_D:
        p.error(
            f"--cells-per-d {args.cells_per_d}: fewer than {MIN_CELLS_PER_D} cells "
            "per D do not resolve the control cylinders (d = D/8)"
        )
    if args.drive_agent is None:
        given = [n for n in DRIVE_ONLY if getattr(args, n) is not None]
        if given:
            flags = ", ".join("--" + n.replace("_", "-") for n in given)
            p.error(f"{flags}: options of the drive mode; give --drive-agent URL")
    _check_file(p, "--log", args.log)
    _check_file(p, "--json", args.json)


def _main_serve(args, p) -> int:
    facts = _facts_from(args, p)
    token = args.token or os.environ.get("JAXFLOW_TOKEN") or None
    try:
        rpc.check_bind(args.host, token)
    except ValueError as err:
        p.error(str(err))
    backend = None
    if args.backend == "cfd":
        try:
            backend = CfdBackend(
                facts,
                args.seed,
                noise_std=args.sensor_noise,
                preset=args.preset,
                cells_per_d=args.cells_per_d,
            )
        except ValueError as err:
            p.error(f"--backend cfd: {err}")
        facts = facts.replace(eps_max=backend.eps_max)
        backend.facts = facts
    emulator = TankEmulator(
        facts,
        backend,
        seed=args.seed,
        noise_std=args.sensor_noise,
        speedup=args.speedup,
        lockstep=args.lockstep,
        watchdog_s=args.watchdog_s,
        log=args.log,
        log_steps=args.log_steps,
    )
    try:
        server = rpc.Server(args.host, args.port, token=token)
    except OSError as err:
        emulator.close()
        print(
            f"tank emulator: cannot listen on {args.host}:{args.port}: {err}",
            file=sys.stderr,
        )
        return 1
    for name, method in emulator.methods().items():
        server.register_function(method, name)

    def terminate(signum, frame):
        raise KeyboardInterrupt

    signal.signal(signal.SIGTERM, terminate)
    emulator._log(
        "listening",
        host=args.host,
        port=server.port,
        lockstep=args.lockstep,
        speedup=args.speedup,
        backend=args.backend,
    )
    print(f"tank emulator listening on http://{args.host}:{server.port}/", flush=True)
    try:
        server.serve_forever(poll_interval=0.2)
    except KeyboardInterrupt:
        pass
    finally:
        server.server_close()
        emulator.close()
    return 0


def _main_drive(args, p) -> int:
    if args.episodes is None or args.episodes < 1:
        p.error("--drive-agent needs --episodes N (N >= 1)")
    if args.updates < 0:
        p.error(f"--updates must be >= 0, got {args.updates}")
    if args.eval_every is not None and args.eval_every < 1:
        p.error(f"--eval-every must be >= 1, got {args.eval_every}")
    if args.restore is not None and args.restore < 0:
        p.error(f"--restore must be a checkpoint number >= 0, got {args.restore}")
    facts = _facts_from(args, p)
    cal = None
    if args.calibration is not None:
        try:
            cal = load_calibration(args.calibration)
        except ValueError as err:
            p.error(str(err))
    token = args.token or os.environ.get("JAXFLOW_TOKEN") or None
    try:
        rpc.connect(args.drive_agent, token=token)
    except ValueError as err:
        p.error(f"--drive-agent: {err}")

    def show(result):
        if not args.no_progress:
            print(json.dumps(result), flush=True)

    try:
        results = drive_agent(
            args.drive_agent,
            args.episodes,
            mode=args.mode,
            calibration=cal,
            updates=args.updates,
            eval_every=args.eval_every or 0,
            speedup=args.speedup,
            lockstep=args.lockstep,
            facts=facts,
            seed=args.seed,
            noise_std=args.sensor_noise,
            resume_from=args.restore,
            token=token,
            timeout=args.timeout,
            log=args.log,
            on_episode=show,
        )
    except AgentError as err:
        print(f"tank emulator: stopped: {err}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        return 130
    if args.json is not None:
        tmp = f"{args.json}.tmp-{os.getpid()}"
        with open(tmp, "w", encoding="utf-8") as f:
            json.dump(results, f, indent=2)
        os.replace(tmp, args.json)
    return 0


def main(argv=None) -> int:
    p = _parser()
    args = p.parse_args(argv)
    _check_options(args, p)
    if args.drive_agent is not None:
        return _main_drive(args, p)
    return _main_serve(args, p)


if __name__ == "__main__":
    sys.exit(main())
