"""The agent as an XML-RPC server for the lab's client (protocol A).

Fan et al. (arXiv 2003.03419, Sec. 4) ran TD3 on a towing tank whose lab program
called the agent over XML-RPC: at every control tick (10 Hz) the lab sends the
measured forces and applies the rotation rates it gets back; after each tow it asks
the agent to train while the carriage returns. ``../shared/TANK_PROTOCOL.md``
("Protocol A") fixes the method names and payloads so that a client written for the
paper's published server works unchanged:

* ``init(k)``, ``restore(k)``: a fresh agent (``k = -1``) or checkpoint ``k``;
* ``start_episode(x)``: ``x = -1`` (the simulation client sends ``"Cl_Cd"``
  strings) or a list of ``6 n`` raw voltages of the still cylinders (the tare);
* ``request_stochastic_action(s)`` / ``request_deterministic_action(s)``: ``s`` a
  string ``"Cl_Cd"`` (answered ``"a1_a2"``) or a voltage list (answered
  ``[a1, a2]``);
* ``train(steps)``, ``save(any)``, ``save_eval(episode, repeat)``.

What this server does differently from the published one, on purpose:

* Every bad payload or call in the wrong order is an XML-RPC fault that names what
  was wrong (``jaxflow.tank.rpc`` codes): the published client, on any failure, silently
  applied zero rotation, so a silent default here would corrupt a tow unnoticed.
* ``train`` stores the episode and returns at once; the critic updates run in a
  background thread, and the next ``start_episode`` (or ``save``, ``init``,
  ``restore``) waits for them. An exception there is reported on the next call.
* The per-step work (Kalman filter and actor) is one jitted function, compiled
  before the server announces itself, so a request takes about a millisecond.

The agent's observation is the (filtered) ``(Cd, Cl)``, the order of the project's
simulated task (``CylinderTask.obs_order = "cd_cl"``), so an agent trained in
simulation reads the tank's state the same way; the wire order stays the
published client's ``Cl_Cd``.

The run folder follows the project's one run protocol (``agents.runfolder``):
``--run-dir DIR`` must be absent or empty (anything else is refused, naming what is
there), and ``config.json`` (the manifest: command, argv, every option but the token,
the settings, package versions, devices, host, pid and the state: running, finished
once stopped, failed with the error line, the highest episode recorded) is written
before the server answers; then
``checkpoints/episode_KKKK/``, ``episodes/episode_KKKK.npz``,
``eval/episode_EEEE_R.npz`` and ``metrics.csv``. ``--resume DIR`` is the one way to
serve a folder again (so the client's ``init(k)``/``restore(k)`` finds its
checkpoints): its stored settings are used, an option typed beside it must equal the
stored one (but ``--host``, ``--port``, ``--token``, ``--verbose``). The server
starts with a fresh agent either way: the client chooses the checkpoint.

    python -m agents.serve --port 8000 --case I --calibration cal.txt \\
        --run-dir runs/serve-case-I
    python -m agents.serve --port 8000 --resume runs/serve-case-I
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import functools
import io
import json
import logging
import math
import os
import re
import signal
import sys
import threading
import time
from pathlib import Path
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from agents import buffer as replay
from agents import checkpoint, runfolder
from agents.runfolder import MANIFEST, RunError
from agents.td3 import TD3Config, TD3Params, make_td3
from jaxflow import filters
from jaxflow.envs.cylinders import (
    CASES,
    FILTERS,
    REWARD_PARAMS,
    REWARDS,
    TANK_RE_D_SMALL,
    EnvParams,
    reward,
    skin_friction_coefficient,
)
from jaxflow.tank import calibration as sensor
from jaxflow.tank import protocol, rpc

log = logging.getLogger("agents.serve")

#: The tank's largest rotation rate eps = omega d / 2U (Fan et al., Sec. 4).
TANK_EPS_MAX = 3.66
#: d / D of the control cylinders (Fan et al., Table 1).
D_RATIO = 0.125
#: Largest |Cl|, |Cd| accepted: far beyond any physical value (Cd ~ 1), small
#: enough that squares stay finite in float32, so a glitch cannot poison the buffer.
MAX_COEFFICIENT = 1e4
#: Critic updates per compiled chunk: ``train(steps)`` runs ``steps // CHUNK``
#: chunks and one remainder, so a huge ``steps`` never builds a huge scan.
UPDATE_CHUNK = 1000
#: Most critic updates one ``train`` call may ask for (~17 h at the paper's size):
#: a typo of a few zeros should be refused, not block the next tow for days.
MAX_TRAIN_STEPS = 10_000_000
METRICS_FIELDS = (
    "episode", "steps", "updates", "transitions", "buffer", "cd_mean", "cl_mean",
    "return", "critic_loss", "wall_s",
)

BAD_ARGUMENT, WRONG_STATE, INTERNAL = (
    protocol.BAD_ARGUMENT,
    protocol.WRONG_STATE,
    protocol.INTERNAL,
)
# Java's Float.toString and Python's repr both fit this; no "NaN", "Infinity",
# whitespace, underscores or non-ASCII digits.
_NUMBER = re.compile(r"[+-]?(?:[0-9]+\.?[0-9]*|\.[0-9]+)(?:[eE][+-]?[0-9]+)?")


def _show(payload: Any, limit: int = 80) -> str:
    """A short ``repr`` of a payload for a fault message."""
    text = repr(payload)
    return text if len(text) <= limit else text[: limit - 3] + "..."


def _is_int(value: Any) -> bool:
    # XML-RPC booleans arrive as Python bools, which are ints: refuse them.
    return isinstance(value, int) and not isinstance(value, bool)


@dataclasses.dataclass(frozen=True)
class ServeConfig:
    """Settings of one agent server (frozen; written to ``run_dir/config.json``).

    Defaults: Fan et al. (arXiv 2003.03419), Table 1 (TD3) and Sec. 4 (tank case I:
    Kalman filter, reward ``-sgn(Cd) Cd^2 - 0.1 Cl^2``). ``reward = "power"`` is the
    power-gain efficiency ``eta`` with one action (``eps2 = -eps1``); ``cd0 = 0`` is
    the published code's eta, which drops ``Cd0`` (the paper's tank: 1.171).
    ``explore_std = None`` means 0.1, or 0.01 for the power task.
    """

    run_dir: str = "runs/serve"
    filter: str = "kalman"
    reward: str = "drag-lift"
    one_action: bool = False
    calibration: str | None = None  # the sensor's 6x6 calibration matrix file
    eps_max: float = TANK_EPS_MAX
    c_f: float = skin_friction_coefficient(TANK_RE_D_SMALL)
    cd0: float = 0.0
    explore_std: float | None = None
    seed: int = 0
    hidden: tuple[int, ...] = (256, 256)
    batch: int = 512
    lr: float = 1e-4
    capacity: int = 1_000_000
    verbose: bool = False

    def __post_init__(self):
        if self.filter not in FILTERS:
            raise ValueError(f"filter must be one of {FILTERS}, got {self.filter!r}")
        if self.reward not in REWARDS:
            raise ValueError(f"reward must be one of {REWARDS}, got {self.reward!r}")
        if self.reward == "power" and not self.one_action:
            # Fan et al.'s power task turns the two cylinders as eps2 = -eps1.
            object.__setattr__(self, "one_action", True)
        if self.explore_std is None:
            std = 0.01 if self.reward == "power" else 0.1
            object.__setattr__(self, "explore_std", std)
        for name, low, strict in (("eps_max", 0.0, True), ("c_f", 0.0, False),
                                  ("explore_std", 0.0, False), ("lr", 0.0, True),
                                  ("cd0", None, False)):
            value = getattr(self, name)
            ok = (isinstance(value, int | float) and not isinstance(value, bool)
                  and math.isfinite(value))
            if ok and low is not None:
                ok = value > low if strict else value >= low
            if not ok:
                bound = "" if low is None else (" > 0" if strict else " >= 0")
                raise ValueError(
                    f"{name} must be a finite number{bound}, got {value!r}"
                )
        if not _is_int(self.seed):
            raise ValueError(f"seed must be an integer, got {self.seed!r}")
        object.__setattr__(self, "hidden", tuple(self.hidden))
        # TD3Config checks the network and buffer sizes.
        self.td3_config()

    @property
    def action_dim(self) -> int:
        return 1 if self.one_action else 2

    def td3_config(self) -> TD3Config:
        return TD3Config(obs_dim=2, action_dim=self.action_dim, hidden=self.hidden,
                         batch_size=self.batch, capacity=self.capacity)

    def td3_params(self) -> TD3Params:
        return TD3Params(learning_rate=float(self.lr),
                         explore_std=float(self.explore_std))

    def env_params(self) -> EnvParams:
        """The reward's parameters (``jaxflow.envs.cylinders.reward``)."""
        return EnvParams(
            eps_max=float(self.eps_max),
            **REWARD_PARAMS[self.reward],
            cd0=float(self.cd0),
            c_f=float(self.c_f),
            d_ratio=D_RATIO,
        )

    def kalman_params(self) -> filters.KalmanParams:
        """The published filter (Q = 0.25, R = 11), or a pass-through."""
        return filters.KalmanParams(enabled=1.0 if self.filter == "kalman" else 0.0)


# -- payload parsing ---------------------------------------------------------------


def parse_state_string(payload: Any) -> tuple[float, float]:
    """``"Cl_Cd"`` -> ``(cl, cd)``, strictly: two finite decimal numbers.

    Numbers as Java's ``String.valueOf(float)`` prints them (``1.2E-4``) or as any
    plain decimal; anything else (``NaN``, ``Infinity``, spaces, a third field) is a
    ``BAD_ARGUMENT`` fault naming the payload.
    """
    if not isinstance(payload, str):
        raise rpc.fault(BAD_ARGUMENT,
                        f"expected a 'Cl_Cd' string, got {_show(payload)}")
    parts = payload.split("_")
    if len(parts) != 2:
        raise rpc.fault(
            BAD_ARGUMENT,
            f"expected a state 'Cl_Cd' of two numbers joined by '_', got "
            f"{_show(payload)} ({len(parts)} fields)",
        )
    values = []
    for name, part in zip(("Cl", "Cd"), parts, strict=True):
        if len(part) > 64 or not _NUMBER.fullmatch(part):
            raise rpc.fault(
                BAD_ARGUMENT,
                f"{name} in the state {_show(payload)} is not a finite decimal "
                f"number: {_show(part)}",
            )
        values.append(_coefficient(float(part), name, f"the state {_show(payload)}"))
    return values[0], values[1]


def _coefficient(value: float, name: str, where: str) -> float:
    if not (math.isfinite(value) and abs(value) <= MAX_COEFFICIENT):
        raise rpc.fault(
            BAD_ARGUMENT,
            f"{name} = {value!r} from {where} is not a finite coefficient of "
            f"magnitude <= {MAX_COEFFICIENT:g}",
        )
    return value


def parse_voltages(payload: Any) -> np.ndarray:
    """A channel-major list of ``6 n`` raw voltages -> float64 array, checked.

    Faults (``BAD_ARGUMENT``): not a list, a length that is not a positive multiple
    of 6, an element that is not a number (booleans included), a non-finite value.
    """
    if not isinstance(payload, list):
        raise rpc.fault(BAD_ARGUMENT,
                        f"expected a list of voltages, got {_show(payload)}")
    n = len(payload)
    if n == 0 or n % 6:
        raise rpc.fault(
            BAD_ARGUMENT,
            f"the voltage list must hold 6 channels x n samples (a positive "
            f"multiple of 6 numbers, channel-major), got {n} values",
        )
    if not all(type(v) is float for v in payload):  # XML-RPC doubles: the fast path
        for i, v in enumerate(payload):
            if isinstance(v, bool) or not isinstance(v, int | float):
                raise rpc.fault(
                    BAD_ARGUMENT,
                    f"voltage {i} (channel {i // (n // 6)}) is {_show(v, 40)} of "
                    f"type {type(v).__name__}, not a number",
                )
            if isinstance(v, int) and abs(v) > 2**53:
                raise rpc.fault(BAD_ARGUMENT, f"voltage {i} = {v} is out of range")
    volts = np.asarray(payload, np.float64)
    bad = ~np.isfinite(volts)
    if bad.any():
        i = int(np.argmax(bad))
        raise rpc.fault(BAD_ARGUMENT, f"voltage {i} is {volts[i]!r}, not finite")
    return volts


def format_action(action: np.ndarray) -> str:
    """``"a1_a2"``: exact decimals that Java's ``Float.parseFloat`` reads back."""
    return "_".join(repr(float(a)) for a in action)


class _Programs(NamedTuple):
    td3: Any
    policy_step: Any
    rewards: Any
    init_agent: Any
    init_buffer: Any
    store: Any
    update: Any


@functools.lru_cache(maxsize=8)
def _programs(td3_config: TD3Config) -> _Programs:
    """The jitted pieces of a server, cached by the network and buffer shapes, so
    that servers built alike in one process (tests, notebooks) share their
    compilations. Hyperparameters, filter and reward constants are arguments."""
    td3 = make_td3(td3_config)
    one_action = td3_config.action_dim == 1

    def policy_step(agent, kf, z, key, hp, kp, stochastic: bool):
        """Filter the measured (Cd, Cl) (Fan et al. Sec. 2.3), then act."""
        kf, obs = filters.update(kf, z, kp)
        if stochastic:
            key, k_act = jax.random.split(key)
            a = td3.explore(agent, obs, k_act, hp)
        else:
            a = td3.act(agent, obs)
        if one_action:
            # The power task's eps2 = a eps_max = -eps1, as the simulated task
            # (CylinderTask.one_action) and TankEnv have it, so a policy moves
            # between them unchanged. The published server sent [a, -a]: the
            # same payload shape, the opposite labelling of the action.
            a = jnp.concatenate([-a, a])
        # One array back to the host: one transfer per request.
        return kf, key, jnp.concatenate([obs, a])

    def rewards(next_obs, action, env_params):
        """r(s_{i+1}, a_i) of ``jaxflow.envs.cylinders.reward`` per transition."""
        eps = action * env_params.eps_max
        return jax.vmap(reward, in_axes=(0, 0, 0, None))(
            next_obs[:, 0], next_obs[:, 1], eps, env_params
        )

    return _Programs(
        td3=td3,
        policy_step=jax.jit(policy_step, static_argnames="stochastic"),
        rewards=jax.jit(rewards),
        # Jitted: eager, flax's init compiles dozens of small programs (~4 s).
        init_agent=jax.jit(td3.init),
        init_buffer=jax.jit(replay.init, static_argnums=(0, 1, 2)),
        store=jax.jit(replay.add),
        update=jax.jit(td3.update, static_argnums=3),
    )


# -- the server state ----------------------------------------------------------------


class AgentServer:
    """Protocol A's agent, usable in-process; :func:`make_server` serves it.

    Public methods are the protocol's (same names, arguments and returns); each
    raises an ``xmlrpc.client.Fault`` (codes of ``jaxflow.tank.protocol``) that names
    what was wrong. Also: :meth:`wait` (join a running training), :meth:`close`,
    :meth:`status` and the read-only properties ``episode`` (episodes trained),
    ``buffer_size`` and ``run_dir``.

    State: the TD3 agent (``agents.td3``), the replay buffer (``agents.buffer``,
    kept across episodes), a PRNG key, the Kalman filter (``jaxflow.filters``), the
    episode record (measured and filtered ``(Cd, Cl)``, and the action sent, per
    step) and the episode counter ``k``.
    """

    def __init__(self, config: ServeConfig, *, calibration: np.ndarray | None = None,
                 facts: Any = None, warm_up: bool = True, resume: bool = False,
                 record: dict | None = None):
        if not isinstance(config, ServeConfig):
            raise TypeError(f"expected a ServeConfig, got {type(config).__name__}")
        if not isinstance(resume, bool):
            raise TypeError(f"resume must be True or False, got {resume!r}")
        self.config = config
        self._run_dir = Path(config.run_dir)
        self._calibration = None if calibration is None else np.asarray(
            calibration, np.float64)
        self._facts = facts
        if self._calibration is None and config.calibration is not None:
            # load_calibration raises a ValueError naming the file if it is bad.
            self._calibration = sensor.load_calibration(config.calibration)
        if self._calibration is not None:
            if self._calibration.shape != (6, 6) or not np.isfinite(
                    self._calibration).all():
                raise ValueError(
                    f"the calibration must be a finite 6x6 matrix, got shape "
                    f"{self._calibration.shape}"
                )
            if self._facts is None:
                self._facts = protocol.TankFacts()
        # The folder is checked before anything is built, written once it is.
        if resume:
            stored = open_run_dir(self._run_dir)
            runfolder.check_settings_match(stored, dataclasses.asdict(config),
                                           free=RESUME_FREE_SETTINGS)
        else:
            runfolder.check_new(self._run_dir, COMMAND)
        self._td3_config = config.td3_config()
        self._hp = config.td3_params()
        self._env_params = config.env_params()
        self._kalman = config.kalman_params()
        # On the device once, so a request transfers none of these constants.
        self._constants = jax.device_put((self._hp, self._kalman))
        self._env_constants = jax.device_put(self._env_params)
        programs = _programs(self._td3_config)
        self._td3 = programs.td3
        self._policy_step, self._rewards = programs.policy_step, programs.rewards
        self._init_agent, self._init_buffer = programs.init_agent, programs.init_buffer
        self._store, self._update = programs.store, programs.update
        self._lock = threading.RLock()
        self._worker: threading.Thread | None = None
        self._error: str | None = None
        self._fresh()
        self._manifest = new_manifest(config, record,
                                      stored.manifest if resume else None)
        self._write_manifest()
        if warm_up:
            try:
                self._warm_up()
            except BaseException as err:
                self._set_state(status="failed", error=runfolder.error_line(err))
                raise

    # -- compiled pieces -------------------------------------------------------------
    def _reward_values(self, next_obs: np.ndarray, action: np.ndarray) -> np.ndarray:
        # Padded to a power of two (>= 512, a tow's ~360 steps) so one compiled
        # program serves every episode length.
        n = len(next_obs)
        if n == 0:
            return np.zeros(0, np.float32)
        size = max(512, 1 << (n - 1).bit_length())
        pad = ((0, size - n), (0, 0))
        r = self._rewards(np.pad(next_obs, pad).astype(np.float32),
                          np.pad(action, pad).astype(np.float32), self._env_constants)
        return np.asarray(r)[:n]

    def _warm_up(self):
        """Compile the per-step programs and the reward before serving."""
        t0 = time.perf_counter()
        kf = filters.init(self._kalman, 2)
        z = jnp.zeros(2, jnp.float32)
        for stochastic in (True, False):
            out = self._policy_step(self._agent, kf, z, self._key,
                                    *self._constants, stochastic)
            np.asarray(out[2])
        self._reward_values(np.zeros((2, 2), np.float32), np.zeros((2, 2), np.float32))
        if self._calibration is not None:
            # The numpy conversion path, so its imports happen now, not mid-tow.
            self._convert(parse_voltages([0.0] * 6), None)
        log.info("compiled the per-step programs in %.2f s", time.perf_counter() - t0)

    # -- state helpers -------------------------------------------------------------
    def _fresh(self):
        """A new agent, an empty buffer and the seed's key (``init(-1)``)."""
        k_agent, key = jax.random.split(jax.random.key(self.config.seed))
        self._agent = self._init_agent(k_agent)
        self._buffer = self._init_buffer(self._td3_config.capacity, 2,
                                         self._td3_config.action_dim)
        self._key = key
        self._episode = 0
        self._clear_record("idle")

    def _clear_record(self, phase: str):
        self._phase = phase  # "idle" (no episode), "running", "trained"
        self._mode: str | None = None  # "string" or "voltage"
        self._tare: np.ndarray | None = None
        self._kf = filters.init(self._kalman, 2)
        self._unfiltered: list[np.ndarray] = []
        self._filtered: list[np.ndarray] = []
        self._actions: list[np.ndarray] = []

    def _tree(self) -> dict:
        return {"agent": self._agent, "buffer": self._buffer, "key": self._key,
                "episode": self._episode}

    def _checkpoint_dir(self, k: int) -> Path:
        return self._run_dir / "checkpoints" / f"episode_{k:04d}"

    def _saved_episodes(self) -> list[int]:
        root = self._run_dir / "checkpoints"
        found = []
        if root.is_dir():
            for d in root.iterdir():
                m = re.fullmatch(r"episode_([0-9]+)", d.name)
                if m and checkpoint.exists(d):
                    found.append(int(m.group(1)))
        return sorted(found)

    def wait(self) -> None:
        """Block until a background training (if any) has finished."""
        worker = self._worker
        if worker is not None:
            worker.join()

    def _report_error(self):
        # The worker's exception, once, on the next call (never lost).
        with self._lock:
            error, self._error = self._error, None
        if error is not None:
            raise rpc.fault(INTERNAL, error)

    def _settle(self):
        """Wait for a training, then report its failure if it failed."""
        if self._worker is not None and self._worker.is_alive():
            log.info("waiting for the running training to finish")
        self.wait()
        self._report_error()

    def _need_calibration(self):
        if self._calibration is None:
            raise rpc.fault(
                BAD_ARGUMENT,
                "got a voltage list, but this server has no sensor calibration: "
                "start it with --calibration FILE (the 6x6 matrix)",
            )

    def _convert(self, volts: np.ndarray, tare: np.ndarray | None) -> np.ndarray:
        """Voltages -> ``(cl, cd)`` through ``jaxflow.tank.calibration``."""
        self._need_calibration()
        try:
            coeffs = sensor.volts_to_coefficients(
                volts, self._calibration, self._facts, tare=tare)
        except ValueError as err:
            raise rpc.fault(BAD_ARGUMENT, f"bad voltage list: {err}") from err
        coeffs = np.asarray(coeffs, np.float64).reshape(2)
        for name, c in zip(("Cl", "Cd"), coeffs, strict=True):
            _coefficient(float(c), name, "the voltages (check the calibration)")
        return coeffs

    # -- protocol A ----------------------------------------------------------------
    def init(self, k: Any) -> bool:
        """``k = -1``: a fresh agent and buffer -> False; ``k >= 0``: restore
        checkpoint ``k`` -> True (a missing one is a fault, never a fresh agent)."""
        if not _is_int(k) or k < -1:
            raise rpc.fault(BAD_ARGUMENT,
                            f"init takes an episode number >= 0, or -1 for a fresh "
                            f"agent; got {_show(k)}")
        self._settle()
        if k == -1:
            with self._lock:
                self._fresh()
            log.info("fresh agent (seed %d)", self.config.seed)
            return False
        return self.restore(k)

    def restore(self, k: Any) -> bool:
        """Restore the agent, buffer, key and counter saved as episode ``k``."""
        if not _is_int(k) or k < 0:
            raise rpc.fault(BAD_ARGUMENT,
                            f"restore takes an episode number >= 0, got {_show(k)}")
        self._settle()
        directory = self._checkpoint_dir(k)
        if not checkpoint.exists(directory):
            have = self._saved_episodes()
            held = ", ".join(map(str, have)) if have else "none"
            raise rpc.fault(
                BAD_ARGUMENT,
                f"no checkpoint for episode {k} in {directory.parent}: it holds "
                f"episodes {held}",
            )
        with self._lock:
            try:
                tree = checkpoint.restore(directory, self._tree())
            except ValueError as err:
                saved = checkpoint.read_metadata(directory).get("config", {})
                raise rpc.fault(
                    BAD_ARGUMENT,
                    f"checkpoint {directory} does not fit this server's agent "
                    f"(saved with {_show(saved, 200)}): {err}",
                ) from err
            self._agent, self._buffer = tree["agent"], tree["buffer"]
            self._key, self._episode = tree["key"], int(tree["episode"])
            self._clear_record("idle")
        log.info("restored episode %d from %s (buffer %d)", k, directory,
                 self.buffer_size)
        return True

    def start_episode(self, x: Any) -> bool:
        """A new episode: clear the record, reset the filter; a voltage list is the
        tare (the still cylinders' reading). Waits for a running ``train``."""
        if isinstance(x, list):
            volts = parse_voltages(x)
            self._need_calibration()
            tare_fn = True
        elif isinstance(x, int | float) and not isinstance(x, bool) and x == -1:
            tare_fn = False
        else:
            raise rpc.fault(
                BAD_ARGUMENT,
                f"start_episode takes -1 (string states) or a list of 6 n raw "
                f"voltages (the tare), got {_show(x)}",
            )
        self._settle()
        with self._lock:
            tare = self._convert(volts, None) if tare_fn else None
            if self._phase == "running" and self._actions:
                log.info("discarding the untrained record of %d steps",
                         len(self._actions))
            self._clear_record("running")
            self._mode = "voltage" if tare_fn else "string"
            self._tare = tare
        if tare is None:
            log.info("episode %d started (string states)", self._episode + 1)
        else:
            log.info("episode %d started, tare Cl %.4f Cd %.4f", self._episode + 1,
                     tare[0], tare[1])
        return True

    def request_stochastic_action(self, payload: Any):
        """Filter, act with N(0, explore_std^2) noise, clip to [-1, 1], record."""
        return self._request(payload, stochastic=True)

    def request_deterministic_action(self, payload: Any):
        """Filter, act with the deterministic policy (evaluation), record."""
        return self._request(payload, stochastic=False)

    def _request(self, payload: Any, stochastic: bool):
        if isinstance(payload, str):
            cl, cd = parse_state_string(payload)
            mode = "string"
        elif isinstance(payload, list):
            volts = parse_voltages(payload)
            mode = "voltage"
            self._need_calibration()
        else:
            raise rpc.fault(
                BAD_ARGUMENT,
                f"a state is a 'Cl_Cd' string or a list of 6 n raw voltages, got "
                f"{_show(payload)}",
            )
        self._report_error()
        with self._lock:
            if self._phase != "running":
                why = ("the episode was handed to train" if self._phase == "trained"
                       else "no episode has started")
                raise rpc.fault(WRONG_STATE,
                                f"state 'idle': {why}; call start_episode first")
            if mode != self._mode:
                how = "a voltage tare" if self._mode == "voltage" else "-1"
                fix = "-1" if mode == "string" else "the tare voltages"
                raise rpc.fault(
                    WRONG_STATE,
                    f"this episode was started for {self._mode} states (with "
                    f"{how}), but got a {mode} payload; start the episode with {fix}",
                )
            if mode == "voltage":
                cl, cd = self._convert(volts, self._tare)
            z = np.asarray([cd, cl], np.float32)  # the agent's order: (Cd, Cl)
            kf, key, out = self._policy_step(self._agent, self._kf, z, self._key,
                                             *self._constants, stochastic)
            out = np.asarray(out)
            obs, action = out[:2], out[2:]
            if not np.isfinite(out).all():
                raise rpc.fault(
                    INTERNAL,
                    f"the policy gave a non-finite action {action.tolist()} for the "
                    f"state (Cd, Cl) = ({cd!r}, {cl!r}); stop the motors and "
                    "restore a checkpoint",
                )
            self._kf, self._key = kf, key
            self._unfiltered.append(z)
            self._filtered.append(obs)
            self._actions.append(action)
            if self.config.verbose:
                log.info("step %d: Cd %.4f Cl %.4f -> action %s", len(self._actions),
                         obs[0], obs[1], np.array2string(action, precision=3))
        if mode == "string":
            return format_action(action)
        return [float(a) for a in action]

    def _record_arrays(self) -> dict:
        n = len(self._actions)
        state = np.asarray(self._filtered, np.float32).reshape(n, 2)
        action = np.asarray(self._actions, np.float32).reshape(n, 2)
        return {
            "state": state,
            "unfiltered_state": np.asarray(self._unfiltered, np.float32).reshape(n, 2),
            "action": action,
            # r_i = r(s_{i+1}, a_i): the reward follows the action (Fan et al.).
            "reward": self._reward_values(state[1:], action[:-1]),
            "state_order": np.asarray("cd_cl"),
        }

    def train(self, steps: Any) -> bool:
        """Store the episode's transitions, then run ``steps`` critic updates in a
        background thread; returns at once. Fan et al. train after each tow, while
        the carriage returns; the next ``start_episode`` waits for the updates."""
        if not _is_int(steps) or not 0 <= steps <= MAX_TRAIN_STEPS:
            raise rpc.fault(BAD_ARGUMENT,
                            f"train takes a number of critic updates in 0.."
                            f"{MAX_TRAIN_STEPS}, got {_show(steps)}")
        self._report_error()
        with self._lock:
            if self._phase != "running":
                why = ("this episode was already handed to train"
                       if self._phase == "trained" else "no episode has started")
                raise rpc.fault(WRONG_STATE,
                                f"state 'idle': {why}; call start_episode first")
            episode = self._episode + 1
            rec = self._record_arrays()
            n = len(rec["action"])
            act_dim = self._td3_config.action_dim
            # Transitions (s_i, a_i, r(s_{i+1}, a_i), s_{i+1}) of consecutive
            # records; a tow ends on a clock, so none is terminal.
            transitions = replay.Transition(
                obs=rec["state"][:-1],
                action=rec["action"][:-1, :act_dim],
                reward=rec["reward"],
                next_obs=rec["state"][1:],
                terminated=np.zeros(max(n - 1, 0), bool),
                truncated=np.zeros(max(n - 1, 0), bool),
            )
            cap = self._td3_config.capacity
            transitions = replay.Transition(*(x[-cap:] for x in transitions))
            _write_npz(self._run_dir / "episodes" / f"episode_{episode:04d}.npz", rec)
            self._set_state(done=max(episode, self._manifest["state"]["done"]))
            self._key, k_train = jax.random.split(self._key)
            self._phase = "trained"
            summary = {
                "episode": episode, "steps": steps,
                "transitions": len(transitions.reward),
                "cd_mean": _mean(rec["unfiltered_state"][:, 0]),
                "cl_mean": _mean(rec["unfiltered_state"][:, 1]),
                "return": float(np.sum(rec["reward"], dtype=np.float64)),
            }
            worker = threading.Thread(
                target=self._train_worker,
                args=(transitions, k_train, summary),
                name=f"train-episode-{episode}",
                daemon=True,
            )
            self._worker = worker
            worker.start()
        log.info("episode %d: %d steps recorded, return %.4f; training %d updates "
                 "in the background", episode, n, summary["return"], steps)
        return True

    def _train_worker(self, transitions, key, summary):
        t0 = time.perf_counter()
        episode, steps = summary["episode"], summary["steps"]
        stored = False
        try:
            buffer = self._buffer
            if len(transitions.reward):
                buffer = self._store(buffer, transitions)
            with self._lock:
                # Stored transitions are real tank data: keep them even if the
                # updates fail below.
                self._buffer, self._episode = buffer, episode
            stored = True
            size = int(buffer.size)
            losses, done = [], 0
            if steps and not self._td3_config.ready(size):
                log.info("episode %d: the buffer holds %d < one batch of %d "
                         "transitions: stored only, no update yet", episode, size,
                         self._td3_config.batch_size)
            elif steps:
                agent = self._agent
                for i, n in enumerate(_chunks(steps, UPDATE_CHUNK)):
                    agent, metrics = self._update(
                        agent, buffer, jax.random.fold_in(key, i), n, self._hp)
                    losses.append(np.asarray(metrics["critic_loss"], np.float64))
                    done += n
                with self._lock:
                    self._agent = agent
            loss = float(np.concatenate(losses).mean()) if losses else math.nan
            wall = time.perf_counter() - t0
            row = dict(summary, updates=done, buffer=size, critic_loss=loss,
                       wall_s=round(wall, 4))
            _append_metrics(self._run_dir / "metrics.csv", row)
            log.info("episode %d: trained %d updates in %.2f s, critic loss %.4g, "
                     "buffer %d", episode, done, wall, loss, size)
        except BaseException as err:  # noqa: BLE001 - kept for the next call
            what = "the transitions were stored, the agent is unchanged" if stored \
                else "nothing was stored"
            message = (f"the training of episode {episode} failed ({what}): "
                       f"{type(err).__name__}: {err}")
            log.exception(message)
            with self._lock:
                self._error = message

    def save(self, *_: Any) -> bool:
        """Checkpoint agent, buffer, key and counter as episode ``k`` (the number of
        episodes trained), after a running training has finished."""
        self._settle()
        with self._lock:
            k = self._episode
            directory = self._checkpoint_dir(k)
            meta = {"episode": k, "buffer_size": self.buffer_size,
                    "critic_updates": int(self._agent.step),
                    "config": dataclasses.asdict(self.config)}
            checkpoint.save(directory, self._tree(), metadata=meta)
        log.info("saved episode %d to %s", k, directory)
        return True

    def save_eval(self, episode: Any, repeat: Any) -> bool:
        """Write the current record to ``eval/episode_EEEE_R.npz`` (an evaluation
        run, Fan et al. Sec. 4)."""
        for name, value in (("episode", episode), ("repeat", repeat)):
            if not _is_int(value) or value < 0:
                raise rpc.fault(BAD_ARGUMENT,
                                f"save_eval takes integers episode, repeat >= 0; "
                                f"{name} is {_show(value)}")
        self._report_error()
        with self._lock:
            if self._phase == "idle":
                raise rpc.fault(WRONG_STATE,
                                "state 'idle': no episode has been recorded since "
                                "the last init/restore; call start_episode first")
            rec = self._record_arrays()
            path = self._run_dir / "eval" / f"episode_{episode:04d}_{repeat}.npz"
            _write_npz(path, rec)
        log.info("saved the evaluation record (%d steps) to %s", len(rec["action"]),
                 path)
        return True

    # -- other -------------------------------------------------------------------
    @property
    def episode(self) -> int:
        """Episodes trained (``k``; ``save`` writes checkpoint ``k``)."""
        return self._episode

    @property
    def buffer_size(self) -> int:
        return int(self._buffer.size)

    @property
    def run_dir(self) -> Path:
        return self._run_dir

    def status(self) -> dict:
        """A summary for people and tests (not part of protocol A)."""
        with self._lock:
            return {"episode": self._episode, "phase": self._phase, "mode": self._mode,
                    "steps": len(self._actions), "buffer_size": self.buffer_size,
                    "training": bool(self._worker and self._worker.is_alive())}

    def close(self, error: BaseException | None = None) -> None:
        """Wait for a running training (its results land in the run folder), then
        record the server as stopped (``finished``) or, with ``error``, failed."""
        self.wait()
        if error is None:
            self._set_state(status="finished", error=None)
        else:
            self._set_state(status="failed", error=runfolder.error_line(error))

    def _write_manifest(self) -> None:
        with self._lock:
            self._manifest["updated"] = time.strftime("%Y-%m-%dT%H:%M:%S%z")
            self._run_dir.mkdir(parents=True, exist_ok=True)
            checkpoint.atomic_write(
                self._run_dir / MANIFEST,
                json.dumps(self._manifest, indent=2, default=str).encode(),
            )

    def _set_state(self, **fields) -> None:
        with self._lock:
            self._manifest["state"].update(fields)
            self._write_manifest()

    @property
    def manifest(self) -> dict:
        """The run folder's ``config.json`` as last written."""
        return json.loads(json.dumps(self._manifest, default=str))

    def methods(self) -> dict:
        """Protocol A's names -> callables checking their argument count."""
        table = {
            "init": (self.init, (1,), "one argument, k"),
            "start_episode": (self.start_episode, (1,),
                              "one argument, -1 or a voltage list"),
            "request_stochastic_action": (self.request_stochastic_action, (1,),
                                          "one argument, the state"),
            "request_deterministic_action": (self.request_deterministic_action,
                                             (1,), "one argument, the state"),
            "train": (self.train, (1,), "one argument, steps"),
            "save": (self.save, None, "any arguments"),
            "save_eval": (self.save_eval, (2,), "two arguments, episode and repeat"),
            "restore": (self.restore, (1,), "one argument, k"),
        }
        return {name: _with_arity(name, fn, counts, what)
                for name, (fn, counts, what) in table.items()}


def _with_arity(name, fn, counts, what):
    def call(*params):
        if counts is not None and len(params) not in counts:
            raise rpc.fault(BAD_ARGUMENT,
                            f"{name} takes {what}; got {len(params)} arguments")
        return fn(*params)

    call.__name__ = name
    return call


def _chunks(total: int, size: int):
    full, rest = divmod(total, size)
    yield from (size for _ in range(full))
    if rest:
        yield rest


def _mean(x: np.ndarray) -> float:
    return float(np.mean(x, dtype=np.float64)) if len(x) else math.nan


def _write_npz(path: Path, arrays: dict) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    checkpoint.atomic_write(path, buf.getvalue())


def _append_metrics(path: Path, row: dict) -> None:
    """Append a row to the CSV, atomically (the whole file is rewritten)."""
    old = path.read_text() if path.is_file() else ""
    out = io.StringIO()
    writer = csv.DictWriter(out, fieldnames=METRICS_FIELDS, lineterminator="\n")
    if not old:
        writer.writeheader()
    writer.writerow({k: row[k] for k in METRICS_FIELDS})
    checkpoint.atomic_write(path, (old + out.getvalue()).encode())


# -- the run folder -----------------------------------------------------------------
#
# The project's one run protocol (agents.runfolder; experiments.runs re-exports it):
# a new server takes a folder that does not exist or is empty, anything else is
# refused in one line naming what is there; ``--resume DIR`` (``resume=True``) is the
# one way to serve a folder again, only one of this command with the same settings;
# the manifest ``config.json`` is written before the server answers. State:
# ``running`` while serving, ``finished`` once stopped cleanly, ``failed`` with the
# error line; ``done``: the highest episode recorded in the folder. This server's
# own: the token is never stored (``main``), a folder served by any live process of
# this machine is refused, and each resume is listed in the manifest.

COMMAND = "agents.serve"
#: Settings that may differ on resume: where the folder is, how much to log.
RESUME_FREE_SETTINGS = ("run_dir", "verbose")
RunDirError = RunError  # the name this module had for it (tests use it)


def open_run_dir(path) -> runfolder.Run:
    """The run folder ``--resume DIR`` names: a readable run of this command, not
    served by a live process on this machine."""
    manifest = runfolder.read_manifest(path, COMMAND)
    # Any live process counts, not only a python one: two servers writing one
    # folder would mix two agents' checkpoints and records of real tows.
    pid = runfolder.live_pid(manifest, program=None)
    if pid is not None:
        raise RunError(f"--resume {path}: a server is still serving it "
                       f"(process {pid} on this machine)")
    return runfolder.Run(path, manifest, resumed=True)


def new_manifest(config: ServeConfig, record: dict | None,
                 stored: dict | None) -> dict:
    """The manifest of a new server run, or the stored one taken over (resume)."""
    record = dict(record or {})
    settings = dataclasses.asdict(config)
    if stored is None:
        return runfolder.new_manifest(COMMAND, settings=settings,
                                      argv=record.get("argv"),
                                      options=record.get("options"))
    manifest = dict(stored, **runfolder.environment())
    manifest["settings"] = runfolder.json_value(settings)
    manifest.setdefault("resumed", []).append(
        {"time": time.strftime("%Y-%m-%dT%H:%M:%S%z"), "argv": record.get("argv")})
    manifest["state"] = dict(manifest["state"], status="running", error=None)
    return manifest


def make_server(agent: AgentServer, host: str = "127.0.0.1", port: int = 8000, *,
                token: str | None = None) -> rpc.Server:
    """A hardened ``jaxflow.rpc.Server`` (threaded, defusedxml, size cap, token for
    a non-loopback bind) serving ``agent``'s protocol A methods at ``/``."""
    server = rpc.Server(host, port, token=token)
    for name, fn in agent.methods().items():
        server.register_function(fn, name)
    return server


# -- command line ------------------------------------------------------------------

#: Options that may be given anew beside --resume (besides the protocol's own,
#: ``runfolder.PROTOCOL_OPTIONS``): where to listen, the token, the logging.
FREE_OPTIONS = frozenset({"host", "port", "token", "verbose"})


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m agents.serve",
        description=__doc__,
        formatter_class=runfolder.HelpFormatter,
    )
    p.add_argument("--host", default="127.0.0.1",
                   help="address to bind (others than loopback need --token)")
    p.add_argument("--port", type=int, default=8000, help="0 picks a free port")
    p.add_argument("--token", default=None,
                   help="shared token (HTTP basic-auth password); default "
                   "$JAXFLOW_TOKEN; never stored")
    g = p.add_argument_group("run folder (the project's one run protocol)")
    g.add_argument("--run-dir", default=None,
                   help="a new (absent or empty) folder for config, checkpoints, "
                   "records, metrics (default runs/serve-<time>)")
    g.add_argument("--resume", default=None, metavar="DIR",
                   help="serve the run folder DIR again (its checkpoints for the "
                   "client's init(k)/restore(k)), with its stored settings; options "
                   "typed beside it must equal the stored ones (but --host, --port, "
                   "--token, --verbose)")
    a = p.add_argument_group("agent")
    a.add_argument("--case", choices=sorted(CASES),
                   help="the paper's tank case: I (Kalman, drag-lift), II (no "
                   "filter, drag-lift), III (Kalman, drag)")
    a.add_argument("--filter", choices=FILTERS, default=None,
                   help="default kalman (tank cases I, III)")
    a.add_argument("--reward", choices=REWARDS, default=None,
                   help="drag-lift: -sgn(Cd)Cd^2 - 0.1 Cl^2; drag: -sgn(Cd)Cd^2; "
                   "power: eta with one action (default drag-lift)")
    a.add_argument("--one-action", action="store_true",
                   help="one action a, sent as [-a, a] (implied by --reward power)")
    a.add_argument("--calibration", default=None,
                   help="the sensor's 6x6 calibration matrix (voltage payloads)")
    a.add_argument("--eps-max", type=float, default=TANK_EPS_MAX,
                   help="largest rotation rate")
    a.add_argument("--c-f", type=float,
                   default=skin_friction_coefficient(TANK_RE_D_SMALL),
                   help="skin friction of the control cylinders in eta")
    a.add_argument("--cd0", type=float, default=0.0,
                   help="Cd0 in eta (0: the published reward; 1.171: the paper's)")
    a.add_argument("--explore-std", type=float, default=None,
                   help="exploration noise std (default 0.1; 0.01 for power)")
    a.add_argument("--seed", type=int, default=0, help="seed (default 0)")
    a.add_argument("--hidden", type=int, nargs="+", default=[256, 256],
                   metavar="WIDTH", help="hidden layer widths")
    a.add_argument("--batch", type=int, default=512, help="batch size")
    a.add_argument("--lr", type=float, default=1e-4, help="learning rate")
    a.add_argument("--capacity", type=int, default=1_000_000,
                   help="replay buffer size")
    p.add_argument("--verbose", action="store_true", help="log every step")
    # The voltage mode's 0.5 rho U^2 D L: the published server divided by a 2 in
    # cylinder of 20 in span (L/D = 10); the defaults are DESIGN.md's tank (L = 9 D).
    r = p.add_argument_group("the rig (voltage mode; default DESIGN.md's tank)")
    for name, unit in (("rho", "kg/m^3"), ("speed", "m/s, the towing speed U"),
                       ("diameter", "m, the main cylinder's D"),
                       ("span", "m, the submerged length L")):
        r.add_argument(f"--{name}", type=float, default=None,
                       help=f"{unit}, for the voltage mode's coefficients")
    return p


def config_from_args(args: argparse.Namespace) -> ServeConfig:
    """The ``ServeConfig`` of parsed options; a ``ValueError`` says what is wrong."""
    filt, rew = args.filter, args.reward
    if args.case is not None:
        case = CASES[args.case]
        case_filter, case_reward = case["filter"], case["reward"]
        for name, given, implied in (("--filter", filt, case_filter),
                                     ("--reward", rew, case_reward)):
            if given is not None and given != implied:
                raise ValueError(f"--case {args.case} means {name} {implied}, but "
                                 f"{name} {given} was given")
        filt, rew = case_filter, case_reward
    if not 0 <= args.port <= 65535:
        raise ValueError(f"--port must be in 0..65535, got {args.port}")
    if args.calibration is not None and not Path(args.calibration).is_file():
        raise ValueError(f"--calibration: no file {args.calibration}")
    return ServeConfig(
        run_dir=str(args.run_dir), filter=filt or "kalman", reward=rew or "drag-lift",
        one_action=args.one_action, calibration=args.calibration,
        eps_max=args.eps_max, c_f=args.c_f, cd0=args.cd0,
        explore_std=args.explore_std, seed=args.seed, hidden=tuple(args.hidden),
        batch=args.batch, lr=args.lr, capacity=args.capacity, verbose=args.verbose,
    )


def facts_from_args(args):
    """The rig's facts for the voltage mode: DESIGN.md's tank, with ``--rho``,
    ``--speed``, ``--diameter`` and ``--span`` where given (ValueError if bad)."""
    given = {"rho": args.rho, "U": args.speed, "D": args.diameter, "L": args.span}
    facts = protocol.TankFacts()
    return facts.replace(**{k: v for k, v in given.items() if v is not None})


def _scrubbed(argv: list[str]) -> list[str]:
    """``argv`` without the token's value."""
    out, skip = [], False
    for a in argv:
        if skip:
            skip = False
        elif a == "--token":
            skip = True
        elif not a.startswith("--token="):
            out.append(a)
    return out


def resolve_args(parser: argparse.ArgumentParser, argv: list[str]):
    """The options to serve with: as typed for a new run; for ``--resume DIR`` the
    stored ones, with the free ones as typed now (a differing other one is an
    error). Returns ``(args, resume)``."""
    args = parser.parse_args(argv)
    if args.resume is None:
        if args.run_dir is None:
            args.run_dir = str(Path("runs") / f"serve-{time.strftime('%Y%m%d-%H%M%S')}")
        runfolder.check_new(args.run_dir, COMMAND)
        return args, False
    if args.run_dir is not None and Path(args.run_dir).resolve() != Path(
            args.resume).resolve():
        raise RunError("give --resume DIR or --run-dir DIR, not two folders")
    run = open_run_dir(args.resume)
    typed = runfolder.typed_options(parser, argv)
    args = runfolder.check_resume_options(parser, run, args, typed, free=FREE_OPTIONS)
    args.run_dir = args.resume
    return args, True


def main(argv: list[str] | None = None) -> None:
    parser = build_parser()
    argv = list(sys.argv[1:] if argv is None else argv)
    try:
        args, resume = resolve_args(parser, argv)
        token = args.token or os.environ.get("JAXFLOW_TOKEN") or None
        config = config_from_args(args)
        rpc.check_bind(args.host, token)
        facts = facts_from_args(args)
    except ValueError as err:
        parser.error(str(err))
    # This module's logger only: the root's INFO would add jax's backend chatter.
    handler = logging.StreamHandler(sys.stderr)
    handler.setFormatter(logging.Formatter(
        "%(asctime)s.%(msecs)03d %(levelname)s %(message)s", "%Y-%m-%d %H:%M:%S"))
    log.addHandler(handler)
    log.setLevel(logging.INFO)
    log.propagate = False
    options = {k: v for k, v in vars(args).items() if k != "token"}
    try:
        # Bind first, so a port in use leaves no run folder behind.
        server = rpc.Server(args.host, args.port, token=token)
    except OSError as err:
        parser.error(f"cannot bind {args.host}:{args.port}: {err}")
    try:
        agent = AgentServer(config, facts=facts, resume=resume,
                            record={"argv": _scrubbed(argv), "options": options})
    except ValueError as err:  # a bad calibration file, a bad option value
        server.server_close()
        parser.error(str(err))
    for name, fn in agent.methods().items():
        server.register_function(fn, name)
    # A SIGTERM ends serve_forever through the finally below (a clean close).
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(0))
    log.info("run folder %s%s; filter %s, reward %s, %d action(s), explore std %g",
             agent.run_dir, " (resumed)" if resume else "", config.filter,
             config.reward, config.action_dim, config.explore_std)
    print(f"agent server listening on http://{args.host}:{server.port}/", flush=True)
    error = None
    try:
        server.serve_forever()
    except KeyboardInterrupt:
        pass
    except Exception as err:
        error = err
        raise
    finally:
        server.server_close()
        agent.close(error)


if __name__ == "__main__":
    main()
