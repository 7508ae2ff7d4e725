"""The agent that protocol A's server drives: TD3 on the tank's measured forces.

Fan et al. (arXiv 2003.03419, Sec. 4) trained TD3 on a towing tank: at every control
tick (10 Hz) the measured ``(Cl, Cd)`` is filtered (a Kalman filter in cases I and
III, Sec. 2.3), the actor answers the two cylinders' rotation rates, and after each
tow the episode's transitions go to the replay buffer and the critics train while
the carriage returns. :class:`TankAgent` is that agent as typed Python methods; it
knows no XML-RPC (``agents.serve`` decodes the lab's payloads and calls it) and
raises :class:`Refused` with a fault code of ``jaxflow.tank.protocol`` for a call it
refuses, the message naming what was wrong.

State: the TD3 agent (``agents.td3``), the replay buffer (``agents.buffer``, kept
across episodes), a PRNG key, the episode counter ``k`` (episodes trained), and the
record of the current :class:`Episode` (its owner, the measured and filtered
``(Cd, Cl)`` and the action sent per step, its Kalman filter). The observation is the
filtered ``(Cd, Cl)``, the order of the project's simulated task
(``CylinderTask.obs_order = "cd_cl"``), so an agent trained in simulation reads the
tank's state the same way.

One client per episode (issue 18): an episode belongs to the caller that started it
(``start_episode``'s ``owner``: ``jaxflow.tank.rpc.caller()``, the client's
``X-Jaxflow-Client`` id or else its address); another caller's ``act``, ``train`` or
``save_eval`` while it lasts is refused (WRONG_STATE, naming the owner and the
episode), so two labs' requests can never be mixed into one record or one filter.
Another caller's ``start_episode``, ``fresh`` or ``restore`` would end the episode
under its owner's feet, so they are refused too while it is unfinished (neither handed
to ``train`` nor saved by ``save_eval``) and its owner was heard from within
``OWNER_SILENCE_S``; after that silence the owner is taken to be gone (a lab whose
program restarted under a new id) and the caller takes over, the former owner's next
request then refused, naming the new one. A single client is never refused by this
rule.

Files, under ``run_dir`` (the surface writes the manifest): ``episodes/
episode_KKKK.npz`` (the record handed to ``train``), ``eval/episode_EEEE_R.npz``
(``save_eval``), ``metrics.csv`` (one row per training) and ``checkpoints/
episode_KKKK/`` (``save``; ``agents.checkpoint``, atomic).
"""

from __future__ import annotations

import csv
import dataclasses
import functools
import io
import logging
import math
import re
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from agents import buffer as replay
from agents import checkpoint
from agents.td3 import TD3Config, TD3Params, make_td3
from jaxflow import filters, paper
from jaxflow.envs.cylinders import (
    FILTERS,
    REWARD_PARAMS,
    REWARDS,
    EnvParams,
    reward,
)
from jaxflow.tank import protocol

log = logging.getLogger("agents.serve")

#: The paper's tank (``TankFacts``' defaults): eps_max = 3.66 and d / D = 1/8
#: (Fan et al., Sec. 4 and Table 1), the reward's constants.
TANK = protocol.TankFacts()
#: Critic updates per compiled chunk: ``train(steps)`` runs ``steps // CHUNK``
#: chunks and one remainder, so a huge ``steps`` never builds a huge scan.
UPDATE_CHUNK = 1000
#: Most critic updates one ``train`` call may ask for (~17 h at the paper's size):
#: a typo of a few zeros should be refused, not block the next tow for days.
MAX_TRAIN_STEPS = 10_000_000
METRICS_FIELDS = (
    "episode",
    "steps",
    "updates",
    "transitions",
    "buffer",
    "cd_mean",
    "cl_mean",
    "return",
    "critic_loss",
    "wall_s",
)
#: The payload kinds of protocol A: "Cl_Cd" strings, or voltage lists.
MODES = ("string", "voltage")
#: Seconds of silence after which another client may take over an unfinished episode
#: (``start_episode``, ``init``, ``restore``): a lab asks at 10 Hz during a tow, so
#: 30 s of silence means its program is gone (crashed, restarted under a new id).
OWNER_SILENCE_S = 30.0


class Refused(Exception):
    """A call the agent refuses: ``code`` is a fault code of ``jaxflow.tank.protocol``
    (BAD_ARGUMENT, WRONG_STATE, INTERNAL); the message says what was wrong and what
    to do. ``agents.serve`` answers it as an XML-RPC fault."""

    def __init__(self, code: int, message: str):
        super().__init__(message)
        self.code = code


def _is_int(value: Any) -> bool:
    # XML-RPC booleans arrive as Python bools, which are ints: refuse them.
    return isinstance(value, int) and not isinstance(value, bool)


def _show(payload: Any, limit: int = 80) -> str:
    """A short ``repr`` of an argument for a message."""
    text = repr(payload)
    return text if len(text) <= limit else text[: limit - 3] + "..."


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
    eps_max: float = TANK.eps_max
    c_f: float = paper.skin_friction_coefficient(paper.TANK_RE_SMALL)
    cd0: float = 0.0
    explore_std: float | None = None
    seed: int = 0
    hidden: tuple[int, ...] = paper.HIDDEN
    batch: int = paper.BATCH_SIZE
    lr: float = paper.LEARNING_RATE
    capacity: int = paper.BUFFER_CAPACITY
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
        for name, low, strict in (
            ("eps_max", 0.0, True),
            ("c_f", 0.0, False),
            ("explore_std", 0.0, False),
            ("lr", 0.0, True),
            ("cd0", None, False),
        ):
            value = getattr(self, name)
            ok = (
                isinstance(value, int | float)
                and not isinstance(value, bool)
                and math.isfinite(value)
            )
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
        return TD3Config(
            obs_dim=2,
            action_dim=self.action_dim,
            hidden=self.hidden,
            batch_size=self.batch,
            capacity=self.capacity,
        )

    def td3_params(self) -> TD3Params:
        return TD3Params(
            learning_rate=float(self.lr), explore_std=float(self.explore_std)
        )

    def env_params(self) -> EnvParams:
        """The reward's parameters (``jaxflow.envs.cylinders.reward``); d / D is the
        paper's tank's (``TankFacts``)."""
        return EnvParams(
            eps_max=float(self.eps_max),
            **REWARD_PARAMS[self.reward],
            cd0=float(self.cd0),
            c_f=float(self.c_f),
            d_ratio=TANK.d / TANK.D,
        )

    def kalman_params(self) -> filters.KalmanParams:
        """The published filter (Q = 0.25, R = 11), or a pass-through."""
        return filters.KalmanParams(enabled=1.0 if self.filter == "kalman" else 0.0)


# -- the compiled pieces -------------------------------------------------------------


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
    """The jitted pieces of an agent, cached by the network and buffer shapes, so
    that agents built alike in one process (tests, notebooks) share their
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


# -- the episode record --------------------------------------------------------------


@dataclasses.dataclass
class Episode:
    """The record of one protocol A episode, from ``start_episode`` to the next.

    ``number`` is the episode's (``k + 1``: the one ``train`` would make ``k``),
    ``owner`` the caller that started it, ``mode`` its payloads' kind (``MODES``),
    ``tare`` the ``(Cl, Cd)`` subtracted from voltage measurements (None for strings),
    ``kf`` the Kalman filter's state. Per step: ``unfiltered`` and ``filtered``
    ``(Cd, Cl)`` and the ``actions`` sent. ``trained``: handed to ``train`` (kept for
    ``save_eval``, closed to further steps).
    """

    number: int
    owner: str
    mode: str
    tare: np.ndarray | None
    kf: Any
    unfiltered: list = dataclasses.field(default_factory=list)
    filtered: list = dataclasses.field(default_factory=list)
    actions: list = dataclasses.field(default_factory=list)
    trained: bool = False
    saved: bool = False  # written by save_eval: an evaluation episode's end
    #: when the owner was last heard from (``time.monotonic``)
    last_seen: float = dataclasses.field(default_factory=time.monotonic)

    @property
    def steps(self) -> int:
        return len(self.actions)

    def arrays(self, reward_values: Callable) -> dict:
        """The record as arrays (what ``episodes/`` and ``eval/`` hold)."""
        n = self.steps
        state = np.asarray(self.filtered, np.float32).reshape(n, 2)
        action = np.asarray(self.actions, np.float32).reshape(n, 2)
        return {
            "state": state,
            "unfiltered_state": np.asarray(self.unfiltered, np.float32).reshape(n, 2),
            "action": action,
            # r_i = r(s_{i+1}, a_i): the reward follows the action (Fan et al.).
            "reward": reward_values(state[1:], action[:-1]),
            "state_order": np.asarray("cd_cl"),
        }


# -- the agent -----------------------------------------------------------------------


class TankAgent:
    """Protocol A's agent as typed methods (module docstring); ``agents.serve``
    serves it.

    ``on_recorded(episode)`` is called (under the agent's lock) when an episode's
    record has been written to ``episodes/``, so that the run's manifest can count
    it. Nothing is written to ``run_dir`` until a method records something.
    """

    def __init__(
        self,
        config: ServeConfig,
        *,
        run_dir: str | Path | None = None,
        on_recorded: Callable[[int], None] | None = None,
    ):
        if not isinstance(config, ServeConfig):
            raise TypeError(f"expected a ServeConfig, got {type(config).__name__}")
        self.config = config
        self._run_dir = Path(config.run_dir if run_dir is None else run_dir)
        self._on_recorded = on_recorded
        self._td3_config = config.td3_config()
        self._hp = config.td3_params()
        self._kalman = config.kalman_params()
        # On the device once, so a request transfers none of these constants.
        self._constants = jax.device_put((self._hp, self._kalman))
        self._env_constants = jax.device_put(config.env_params())
        programs = _programs(self._td3_config)
        self._policy_step, self._rewards = programs.policy_step, programs.rewards
        self._init_agent, self._init_buffer = programs.init_agent, programs.init_buffer
        self._store, self._update = programs.store, programs.update
        self._lock = threading.RLock()
        self._worker: threading.Thread | None = None
        self._error: str | None = None
        self._fresh_state()

    # -- compiled pieces -------------------------------------------------------------
    def _reward_values(self, next_obs: np.ndarray, action: np.ndarray) -> np.ndarray:
        # Padded to a power of two (>= 512, a tow's ~360 steps) so one compiled
        # program serves every episode length.
        n = len(next_obs)
        if n == 0:
            return np.zeros(0, np.float32)
        size = max(512, 1 << (n - 1).bit_length())
        pad = ((0, size - n), (0, 0))
        r = self._rewards(
            np.pad(next_obs, pad).astype(np.float32),
            np.pad(action, pad).astype(np.float32),
            self._env_constants,
        )
        return np.asarray(r)[:n]

    def warm_up(self) -> float:
        """Compile the per-step programs and the reward; returns the seconds."""
        t0 = time.perf_counter()
        kf = filters.init(self._kalman, 2)
        z = jnp.zeros(2, jnp.float32)
        for stochastic in (True, False):
            out = self._policy_step(
                self._agent, kf, z, self._key, *self._constants, stochastic
            )
            np.asarray(out[2])
        self._reward_values(np.zeros((2, 2), np.float32), np.zeros((2, 2), np.float32))
        return time.perf_counter() - t0

    # -- state -----------------------------------------------------------------------
    def _fresh_state(self):
        """A new agent, an empty buffer and the seed's key."""
        k_agent, key = jax.random.split(jax.random.key(self.config.seed))
        self._agent = self._init_agent(k_agent)
        self._buffer = self._init_buffer(
            self._td3_config.capacity, 2, self._td3_config.action_dim
        )
        self._key = key
        self._episode = 0
        self._record: Episode | None = None

    def _tree(self) -> dict:
        return {
            "agent": self._agent,
            "buffer": self._buffer,
            "key": self._key,
            "episode": self._episode,
        }

    def checkpoint_dir(self, k: int) -> Path:
        return self._run_dir / "checkpoints" / f"episode_{k:04d}"

    def saved_episodes(self) -> list[int]:
        """The episodes with a checkpoint in the run folder, in order."""
        root = self._run_dir / "checkpoints"
        found = []
        if root.is_dir():
            for d in root.iterdir():
                m = re.fullmatch(r"episode_([0-9]+)", d.name)
                if m and checkpoint.exists(d):
                    found.append(int(m.group(1)))
        return sorted(found)

    @property
    def training(self) -> bool:
        """Whether critic updates run in the background now."""
        worker = self._worker
        return worker is not None and worker.is_alive()

    def wait(self) -> None:
        """Block until a background training (if any) has finished."""
        worker = self._worker
        if worker is not None:
            worker.join()

    def report_error(self) -> None:
        """Raise the background training's failure (INTERNAL), once: it is reported
        on the next call, never lost."""
        with self._lock:
            error, self._error = self._error, None
        if error is not None:
            raise Refused(protocol.INTERNAL, error)

    def settle(self) -> None:
        """Wait for a training, then report its failure if it failed."""
        if self.training:
            log.info("waiting for the running training to finish")
        self.wait()
        self.report_error()

    def _phase(self) -> str:
        """``idle`` (no episode since init/restore), ``running``, ``training`` (the
        episode was handed to train, whose updates run in the background) or
        ``trained``."""
        rec = self._record
        if rec is None:
            return "idle"
        if not rec.trained:
            return "running"
        return "training" if self.training else "trained"

    def _state_words(self) -> str:
        """The state for a fault: the real one, with the episode it concerns."""
        rec, phase = self._record, self._phase()
        if rec is None:
            return "state 'idle': no episode has started since the last init/restore"
        if phase == "running":
            return f"state 'running': episode {rec.number} runs ({rec.steps} steps)"
        background = (
            ", whose updates run in the background"
            if phase == "training"
            else ", whose updates are done"
        )
        return f"state '{phase}': episode {rec.number} was handed to train{background}"

    def _check_owner(self, method: str, caller: str) -> None:
        """One client per episode (module docstring): refuse another caller."""
        rec = self._record
        if rec is not None and rec.owner != caller:
            raise Refused(
                protocol.WRONG_STATE,
                f"{method}: episode {rec.number} belongs to another client "
                f"({rec.owner}), not to {caller}; an episode belongs to the client "
                "that called start_episode",
            )
        if rec is not None:
            rec.last_seen = time.monotonic()

    #: ``OWNER_SILENCE_S``, per agent (a test shortens it)
    owner_silence_s = OWNER_SILENCE_S

    def _check_takeover(self, method: str, caller: str) -> None:
        """Refuse ``method`` (which ends the current episode) to another caller
        while that episode is unfinished and its owner is not silent."""
        rec = self._record
        if rec is None or rec.owner == caller or rec.trained or rec.saved:
            return
        silent = time.monotonic() - rec.last_seen
        if silent < self.owner_silence_s:
            raise Refused(
                protocol.WRONG_STATE,
                f"{method}: episode {rec.number} of another client ({rec.owner}) is "
                f"in progress ({rec.steps} steps, last request {silent:.1f} s ago), "
                f"not {caller}'s to end; it is taken over after "
                f"{self.owner_silence_s:g} s of its owner's silence",
            )

    # -- the protocol's operations ---------------------------------------------------
    def fresh(self, *, caller: str = "local") -> None:
        """A fresh agent and buffer (protocol A's ``init(-1)``); ends any episode
        (another client's unfinished one only after its silence)."""
        self.settle()
        with self._lock:
            self._check_takeover("init", caller)
            self._fresh_state()
        log.info("fresh agent (seed %d)", self.config.seed)

    def restore(self, k: int, *, caller: str = "local") -> None:
        """Restore the agent, buffer, key and counter saved as episode ``k`` (a
        missing or unfitting checkpoint is refused, never a fresh agent); ends any
        episode."""
        if not _is_int(k) or k < 0:
            raise Refused(
                protocol.BAD_ARGUMENT,
                f"restore takes an episode number >= 0, got {_show(k)}",
            )
        with self._lock:  # before the folder: refused whatever it holds
            self._check_takeover("restore", caller)
        self.settle()
        directory = self.checkpoint_dir(k)
        if not checkpoint.exists(directory):
            have = self.saved_episodes()
            held = ", ".join(map(str, have)) if have else "none"
            raise Refused(
                protocol.BAD_ARGUMENT,
                f"no checkpoint for episode {k} in {directory.parent}: it holds "
                f"episodes {held}",
            )
        with self._lock:
            self._check_takeover("restore", caller)  # again: it may have changed
            try:
                tree = checkpoint.restore(directory, self._tree())
            except ValueError as err:
                saved = checkpoint.read_metadata(directory).get("config", {})
                raise Refused(
                    protocol.BAD_ARGUMENT,
                    f"checkpoint {directory} does not fit this server's agent "
                    f"(saved with {_show(saved, 200)}): {err}",
                ) from err
            self._agent, self._buffer = tree["agent"], tree["buffer"]
            self._key, self._episode = tree["key"], int(tree["episode"])
            self._record = None
        log.info(
            "restored episode %d from %s (buffer %d)", k, directory, self.buffer_size
        )

    def start_episode(
        self,
        *,
        owner: str = "local",
        mode: str = "string",
        tare: np.ndarray | None = None,
    ) -> int:
        """A new episode of ``owner`` (who may then act, train and save_eval it) with
        ``mode``'s payloads; ``tare`` is the still cylinders' ``(Cl, Cd)``, subtracted
        from every voltage measurement. Waits for a running training first. Returns
        the episode's number."""
        if mode not in MODES:
            raise ValueError(f"mode must be one of {MODES}, got {mode!r}")
        if (tare is None) != (mode == "string"):
            raise ValueError(
                "a voltage episode takes a tare (Cl, Cd); a string one none"
            )
        self.settle()
        with self._lock:
            self._check_takeover("start_episode", owner)
            old = self._record
            if old is not None and not old.trained and old.steps:
                log.info(
                    "discarding the untrained record of episode %d (%d steps)",
                    old.number,
                    old.steps,
                )
            if old is not None and old.owner != owner:
                # Info, as the rest: the server's log shows it; a library user (a
                # benchmark alternating clients) is not warned of its own doing.
                log.info(
                    "episode %d of %s ends: %s starts one", old.number, old.owner, owner
                )
            self._record = Episode(
                number=self._episode + 1,
                owner=owner,
                mode=mode,
                tare=None if tare is None else np.asarray(tare, np.float64),
                kf=filters.init(self._kalman, 2),
            )
            number = self._record.number
        if tare is None:
            log.info("episode %d started by %s (string states)", number, owner)
        else:
            log.info(
                "episode %d started by %s, tare Cl %.4f Cd %.4f",
                number,
                owner,
                tare[0],
                tare[1],
            )
        return number

    def act(
        self, cl_cd, *, stochastic: bool, mode: str = "string", caller: str = "local"
    ) -> np.ndarray:
        """The action ``(a1, a2)`` in [-1, 1] for the measured ``(Cl, Cd)`` (for a
        voltage episode, before the tare is subtracted): filter, act (with
        N(0, explore_std^2) noise when ``stochastic``), record.

        Within an episode only its owner may act. Outside one (before any
        ``start_episode``, or once it was handed to ``train``) a deterministic
        request is answered with the policy alone, as the published server answered
        it at any time: after any running training (as the published server, which
        trained inside the request), from a fresh filter, recording nothing (and no
        tare: voltages are taken as they are). A stochastic one is refused: it
        explores, and exploring is only for an episode's record.
        """
        self.report_error()
        with self._lock:
            rec = self._record
            if rec is not None and not rec.trained:
                return self._step(rec, cl_cd, stochastic, mode, caller)
            if stochastic:
                raise Refused(
                    protocol.WRONG_STATE,
                    f"{self._state_words()}; call start_episode first",
                )
        # Outside an episode, out of the lock: the policy may be training.
        self.settle()
        return self._policy_only(cl_cd)

    def _step(
        self, rec: Episode, cl_cd, stochastic: bool, mode: str, caller: str
    ) -> np.ndarray:
        """One step of the running episode ``rec`` (under the lock)."""
        self._check_owner(f"request_{_kind(stochastic)}_action", caller)
        if mode != rec.mode:
            how = "a voltage tare" if rec.mode == "voltage" else "-1"
            fix = "-1" if mode == "string" else "the tare voltages"
            raise Refused(
                protocol.WRONG_STATE,
                f"this episode was started for {rec.mode} states (with {how}), "
                f"but got a {mode} payload; start the episode with {fix}",
            )
        cl, cd = (float(x) for x in cl_cd)
        if rec.tare is not None:
            where = "the voltages (check the calibration)"
            cl = protocol.check_coefficient(cl - rec.tare[0], "Cl", where)
            cd = protocol.check_coefficient(cd - rec.tare[1], "Cd", where)
        z = np.asarray([cd, cl], np.float32)  # the agent's order: (Cd, Cl)
        kf, key, out = self._policy_step(
            self._agent, rec.kf, z, self._key, *self._constants, stochastic
        )
        out = self._checked(np.asarray(out), cd, cl)
        obs, action = out[:2], out[2:]
        rec.kf, self._key = kf, key
        rec.unfiltered.append(z)
        rec.filtered.append(obs)
        rec.actions.append(action)
        if self.config.verbose:
            log.info(
                "step %d: Cd %.4f Cl %.4f -> action %s",
                rec.steps,
                obs[0],
                obs[1],
                np.array2string(action, precision=3),
            )
        return action

    def _policy_only(self, cl_cd) -> np.ndarray:
        cl, cd = (float(x) for x in cl_cd)
        z = np.asarray([cd, cl], np.float32)
        with self._lock:
            _, _, out = self._policy_step(
                self._agent,
                filters.init(self._kalman, 2),
                z,
                self._key,
                *self._constants,
                False,
            )
        return self._checked(np.asarray(out), cd, cl)[2:]

    @staticmethod
    def _checked(out: np.ndarray, cd: float, cl: float) -> np.ndarray:
        if not np.isfinite(out).all():
            raise Refused(
                protocol.INTERNAL,
                f"the policy gave a non-finite action {out[2:].tolist()} for the "
                f"state (Cd, Cl) = ({cd!r}, {cl!r}); stop the motors and restore a "
                "checkpoint",
            )
        return out

    def train(self, steps: int, *, caller: str = "local") -> int:
        """Store the episode's transitions, then run ``steps`` critic updates in a
        background thread; returns the episode's number at once. Fan et al. train
        after each tow, while the carriage returns; the next ``start_episode`` waits
        for the updates."""
        if not _is_int(steps) or not 0 <= steps <= MAX_TRAIN_STEPS:
            raise Refused(
                protocol.BAD_ARGUMENT,
                f"train takes a number of critic updates in 0.."
                f"{MAX_TRAIN_STEPS}, got {_show(steps)}",
            )
        self.report_error()
        with self._lock:
            rec = self._record
            if rec is None:
                raise Refused(
                    protocol.WRONG_STATE,
                    f"{self._state_words()}; call start_episode first",
                )
            self._check_owner("train", caller)
            if rec.trained:
                raise Refused(
                    protocol.WRONG_STATE,
                    f"state '{self._phase()}': episode {rec.number} was already "
                    "handed to train; call start_episode for the next episode",
                )
            episode = rec.number
            arrays = rec.arrays(self._reward_values)
            n = rec.steps
            act_dim = self._td3_config.action_dim
            # Transitions (s_i, a_i, r(s_{i+1}, a_i), s_{i+1}) of consecutive
            # records; a tow ends on a clock, so none is terminal.
            transitions = replay.Transition(
                obs=arrays["state"][:-1],
                action=arrays["action"][:-1, :act_dim],
                reward=arrays["reward"],
                next_obs=arrays["state"][1:],
                terminated=np.zeros(max(n - 1, 0), bool),
                truncated=np.zeros(max(n - 1, 0), bool),
            )
            cap = self._td3_config.capacity
            transitions = replay.Transition(*(x[-cap:] for x in transitions))
            _write_npz(
                self._run_dir / "episodes" / f"episode_{episode:04d}.npz", arrays
            )
            if self._on_recorded is not None:
                self._on_recorded(episode)
            self._key, k_train = jax.random.split(self._key)
            rec.trained = True
            summary = {
                "episode": episode,
                "steps": steps,
                "transitions": len(transitions.reward),
                "cd_mean": _mean(arrays["unfiltered_state"][:, 0]),
                "cl_mean": _mean(arrays["unfiltered_state"][:, 1]),
                "return": float(np.sum(arrays["reward"], dtype=np.float64)),
            }
            worker = threading.Thread(
                target=self._train_worker,
                args=(transitions, k_train, summary),
                name=f"train-episode-{episode}",
                daemon=True,
            )
            self._worker = worker
            worker.start()
        log.info(
            "episode %d: %d steps recorded, return %.4f; training %d updates "
            "in the background",
            episode,
            n,
            summary["return"],
            steps,
        )
        return episode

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
                log.info(
                    "episode %d: the buffer holds %d < one batch of %d "
                    "transitions: stored only, no update yet",
                    episode,
                    size,
                    self._td3_config.batch_size,
                )
            elif steps:
                agent = self._agent
                for i, n in enumerate(_chunks(steps, UPDATE_CHUNK)):
                    agent, metrics = self._update(
                        agent, buffer, jax.random.fold_in(key, i), n, self._hp
                    )
                    losses.append(np.asarray(metrics["critic_loss"], np.float64))
                    done += n
                with self._lock:
                    self._agent = agent
            loss = float(np.concatenate(losses).mean()) if losses else math.nan
            wall = time.perf_counter() - t0
            row = dict(
                summary,
                updates=done,
                buffer=size,
                critic_loss=loss,
                wall_s=round(wall, 4),
            )
            _append_metrics(self._run_dir / "metrics.csv", row)
            log.info(
                "episode %d: trained %d updates in %.2f s, critic loss %.4g, buffer %d",
                episode,
                done,
                wall,
                loss,
                size,
            )
        except BaseException as err:  # noqa: BLE001 - kept for the next call
            what = (
                "the transitions were stored, the agent is unchanged"
                if stored
                else "nothing was stored"
            )
            message = (
                f"the training of episode {episode} failed ({what}): "
                f"{type(err).__name__}: {err}"
            )
            log.exception(message)
            with self._lock:
                self._error = message

    def save(self) -> Path:
        """Checkpoint agent, buffer, key and counter as episode ``k`` (the number of
        episodes trained), after a running training has finished; returns the
        checkpoint's folder."""
        self.settle()
        with self._lock:
            k = self._episode
            directory = self.checkpoint_dir(k)
            meta = {
                "episode": k,
                "buffer_size": self.buffer_size,
                "critic_updates": int(self._agent.step),
                "config": dataclasses.asdict(self.config),
            }
            checkpoint.save(directory, self._tree(), metadata=meta)
        log.info("saved episode %d to %s", k, directory)
        return directory

    def save_eval(self, episode: int, repeat: int, *, caller: str = "local") -> Path:
        """Write the current record to ``eval/episode_EEEE_R.npz`` (an evaluation
        run, Fan et al. Sec. 4); only the episode's owner may. Returns the path."""
        for name, value in (("episode", episode), ("repeat", repeat)):
            if not _is_int(value) or value < 0:
                raise Refused(
                    protocol.BAD_ARGUMENT,
                    f"save_eval takes integers episode, repeat >= 0; "
                    f"{name} is {_show(value)}",
                )
        self.report_error()
        with self._lock:
            if self._record is None:
                raise Refused(
                    protocol.WRONG_STATE,
                    f"{self._state_words()}: nothing has been recorded; "
                    "call start_episode first",
                )
            self._check_owner("save_eval", caller)
            arrays = self._record.arrays(self._reward_values)
            path = self._run_dir / "eval" / f"episode_{episode:04d}_{repeat}.npz"
            _write_npz(path, arrays)
            self._record.saved = True
        log.info(
            "saved the evaluation record (%d steps) to %s", len(arrays["action"]), path
        )
        return path

    # -- reading -----------------------------------------------------------------------
    @property
    def episode(self) -> int:
        """Episodes trained (``k``; ``save`` writes checkpoint ``k``)."""
        return self._episode

    @property
    def buffer_size(self) -> int:
        return int(self._buffer.size)

    @property
    def buffer(self):
        """The replay buffer (``agents.buffer``)."""
        return self._buffer

    @property
    def params(self):
        """The TD3 agent's state (``agents.td3``: networks, optimisers, ``step``)."""
        return self._agent

    @property
    def record(self) -> Episode | None:
        """The current episode's record (None after init/restore)."""
        return self._record

    @property
    def run_dir(self) -> Path:
        return self._run_dir

    def status(self) -> dict:
        """A summary for people and tests (not part of protocol A)."""
        with self._lock:
            rec = self._record
            return {
                "episode": self._episode,
                "phase": self._phase(),
                "mode": None if rec is None else rec.mode,
                "owner": None if rec is None else rec.owner,
                "steps": 0 if rec is None else rec.steps,
                "buffer_size": self.buffer_size,
                "training": self.training,
            }


def _kind(stochastic: bool) -> str:
    return "stochastic" if stochastic else "deterministic"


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
