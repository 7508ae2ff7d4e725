"""The agent that protocol A's server drives: TD3 on the tank's measured forces.

Fan et al. (arXiv 2003.03419, Sec. 4) trained TD3 on a towing tank: at every control
tick (10 Hz) the measured ``(Cl, Cd)`` is filtered (a Kalman filter in cases I and
III, Sec. 2.3), the actor answers the two cylinders' rotation rates, and after each
tow the episode's transitions go to the replay buffer and the critics train while
the carriage returns. :class:`TankAgent` is that agent as typed Python methods; it
knows no XML-RPC (``agents.serve`` decodes the lab's payloads and calls it) and
raises :class:`agents.tank.refusal.Refused` with a fault code of
``jaxflow.tank.protocol`` for a call it refuses, the message naming what was wrong.

State (:class:`agents.tank.state.AgentState`): the TD3 agent (``agents.td3``), the
replay buffer (``agents.buffer``, kept across episodes), a PRNG key, the episode
counter ``k`` (episodes trained), and the record of the current
:class:`agents.tank.episode.Episode` (its owner, the measured and filtered
``(Cd, Cl)`` and the action sent per step, its Kalman filter). The observation is the
filtered ``(Cd, Cl)``, the order of the project's simulated task
(``CylinderTask.obs_order = "cd_cl"``), so an agent trained in simulation reads the
tank's state the same way. The agent holds its pieces: the action path
(:mod:`agents.tank.actions`), one client per episode (:mod:`agents.tank.ownership`),
the background training (:mod:`agents.tank.training`) and the checkpoints
(:mod:`agents.tank.store`).

Files, under ``run_dir`` (the surface writes the manifest): ``episodes/
episode_KKKK.npz`` (the record handed to ``train``), ``eval/episode_EEEE_R.npz``
(``save_eval``), ``metrics.csv`` (one row per training) and ``checkpoints/
episode_KKKK/`` (``save``; ``agents.checkpoint``, atomic).
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from pathlib import Path

import jax
import numpy as np

from agents.tank.actions import Actor
from agents.tank.config import ServeConfig
from agents.tank.episode import Episode, Rewards, phase
from agents.tank.ownership import OWNER_SILENCE_S, Ownership
from agents.tank.programs import programs
from agents.tank.state import AgentState
from agents.tank.store import CheckpointStore
from agents.tank.training import Trainer

log = logging.getLogger("agents.serve")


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
        run_dir = Path(config.run_dir if run_dir is None else run_dir)
        self._td3_config = config.td3_config()
        compiled = programs(self._td3_config)
        self._init_agent, self._init_buffer = compiled.init_agent, compiled.init_buffer
        self._rewards = Rewards(compiled.rewards, jax.device_put(config.env_params()))
        self.state = AgentState(*self._fresh())
        self._owners = Ownership(OWNER_SILENCE_S)
        self._trainer = Trainer(
            self._td3_config,
            config.td3_params(),
            self.state,
            self._owners,
            self._rewards,
            store=compiled.store,
            update=compiled.update,
            run_dir=run_dir,
            on_recorded=on_recorded,
        )
        self._actor = Actor(config, compiled, self.state, self._owners, self._trainer)
        self._store = CheckpointStore(
            config, run_dir, self.state, self._owners, self._trainer, self._rewards
        )

    def _fresh(self) -> tuple:
        """A new agent, an empty buffer and the seed's key."""
        k_agent, key = jax.random.split(jax.random.key(self.config.seed))
        buffer = self._init_buffer(
            self._td3_config.capacity, 2, self._td3_config.action_dim
        )
        return self._init_agent(k_agent), buffer, key

    def warm_up(self) -> float:
        """Compile the per-step programs and the reward; returns the seconds."""
        t0 = time.perf_counter()
        self._actor.warm_up()
        self._rewards(np.zeros((2, 2), np.float32), np.zeros((2, 2), np.float32))
        return time.perf_counter() - t0

    # -- training in the background ---------------------------------------------------
    @property
    def training(self) -> bool:
        """Whether critic updates run in the background now."""
        return self._trainer.training

    def wait(self) -> None:
        """Block until a background training (if any) has finished."""
        self._trainer.wait()

    def report_error(self) -> None:
        """Raise the background training's failure (INTERNAL), once: it is reported
        on the next call, never lost."""
        self._trainer.report_error()

    def settle(self) -> None:
        """Wait for a training, then report its failure if it failed."""
        self._trainer.settle()

    @property
    def owner_silence_s(self) -> float:
        """``OWNER_SILENCE_S``, per agent (a test shortens it)."""
        return self._owners.silence_s

    @owner_silence_s.setter
    def owner_silence_s(self, seconds: float) -> None:
        self._owners.silence_s = seconds

    # -- the protocol's operations ---------------------------------------------------
    def fresh(self, *, caller: str = "local") -> None:
        """A fresh agent and buffer (protocol A's ``init(-1)``); ends any episode
        (another client's unfinished one only after its silence)."""
        self.settle()
        with self.state.lock:
            self._owners.check_takeover(self.state.record, "init", caller)
            self.state.reset(*self._fresh())
        log.info("fresh agent (seed %d)", self.config.seed)

    def restore(self, k: int, *, caller: str = "local") -> None:
        """Restore the agent, buffer, key and counter saved as episode ``k`` (a
        missing or unfitting checkpoint is refused, never a fresh agent); ends any
        episode."""
        self._store.restore(k, caller=caller)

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
        return self._actor.start_episode(owner, mode, tare)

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
        return self._actor.act(cl_cd, stochastic, mode, caller)

    def train(self, steps: int, *, caller: str = "local") -> int:
        """Store the episode's transitions, then run ``steps`` critic updates in a
        background thread; returns the episode's number at once. Fan et al. train
        after each tow, while the carriage returns; the next ``start_episode`` waits
        for the updates."""
        return self._trainer.train(steps, caller)

    def save(self) -> Path:
        """Checkpoint agent, buffer, key and counter as episode ``k`` (the number of
        episodes trained), after a running training has finished; returns the
        checkpoint's folder."""
        return self._store.save()

    def save_eval(self, episode: int, repeat: int, *, caller: str = "local") -> Path:
        """Write the current record to ``eval/episode_EEEE_R.npz`` (an evaluation
        run, Fan et al. Sec. 4); only the episode's owner may. Returns the path."""
        return self._store.save_eval(episode, repeat, caller=caller)

    def checkpoint_dir(self, k: int) -> Path:
        return self._store.checkpoint_dir(k)

    def saved_episodes(self) -> list[int]:
        """The episodes with a checkpoint in the run folder, in order."""
        return self._store.saved_episodes()

    # -- reading -----------------------------------------------------------------------
    @property
    def episode(self) -> int:
        """Episodes trained (``k``; ``save`` writes checkpoint ``k``)."""
        return self.state.episode

    @property
    def buffer_size(self) -> int:
        return int(self.state.buffer.size)

    @property
    def buffer(self):
        """The replay buffer (``agents.buffer``)."""
        return self.state.buffer

    @property
    def params(self):
        """The TD3 agent's state (``agents.td3``: networks, optimisers, ``step``)."""
        return self.state.params

    @property
    def record(self) -> Episode | None:
        """The current episode's record (None after init/restore)."""
        return self.state.record

    @property
    def run_dir(self) -> Path:
        return self._store.run_dir

    def status(self) -> dict:
        """A summary for people and tests (not part of protocol A)."""
        with self.state.lock:
            rec = self.state.record
            return {
                "episode": self.state.episode,
                "phase": phase(rec, self.training),
                "mode": None if rec is None else rec.mode,
                "owner": None if rec is None else rec.owner,
                "steps": 0 if rec is None else rec.steps,
                "buffer_size": self.buffer_size,
                "training": self.training,
            }
