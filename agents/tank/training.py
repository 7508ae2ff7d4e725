"""The background training of the tank's agent, while the carriage returns.

Fan et al. (arXiv 2003.03419, Sec. 4) train after each tow, during the two-minute
return: ``train`` stores the episode's transitions in the replay buffer (kept across
episodes) and runs the critic updates in a background thread; the next call that
needs the agent waits for them, and a failure there is reported on the next call.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections.abc import Callable
from pathlib import Path

import jax
import numpy as np

from agents import buffer as replay
from agents.tank.episode import Rewards, phase, state_words
from agents.tank.files import append_metrics, write_npz
from agents.tank.ownership import Ownership
from agents.tank.refusal import Refused, is_int, show
from agents.tank.state import AgentState
from agents.td3 import TD3Config, TD3Params
from jaxflow.tank import protocol

log = logging.getLogger("agents.serve")

#: Critic updates per compiled chunk: ``train(steps)`` runs ``steps // CHUNK``
#: chunks and one remainder, so a huge ``steps`` never builds a huge scan.
UPDATE_CHUNK = 1000
#: Most critic updates one ``train`` call may ask for (~17 h at the paper's size):
#: a typo of a few zeros should be refused, not block the next tow for days.
MAX_TRAIN_STEPS = 10_000_000


class Trainer:
    """One agent's training worker over its ``state``. ``store`` (jitted
    ``replay.add``) and ``update`` (TD3's) are the compiled pieces;
    ``on_recorded(episode)`` is told (under the lock) when a record is written to
    ``run_dir/episodes/``."""

    def __init__(
        self,
        td3_config: TD3Config,
        hp: TD3Params,
        state: AgentState,
        owners: Ownership,
        rewards: Rewards,
        *,
        store: Callable,
        update: Callable,
        run_dir: Path,
        on_recorded: Callable[[int], None] | None = None,
    ):
        self._td3_config, self._hp = td3_config, hp
        self._state, self._owners, self._rewards = state, owners, rewards
        self._store, self.update = store, update
        self._run_dir, self._on_recorded = run_dir, on_recorded
        self._worker: threading.Thread | None = None
        self._error: str | None = None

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
        with self._state.lock:
            error, self._error = self._error, None
        if error is not None:
            raise Refused(protocol.INTERNAL, error)

    def settle(self) -> None:
        """Wait for a training, then report its failure if it failed."""
        if self.training:
            log.info("waiting for the running training to finish")
        self.wait()
        self.report_error()

    def state_words(self) -> str:
        """The agent's state for a fault (``episode.state_words``)."""
        return state_words(self._state.record, self.training)

    def train(self, steps: int, caller: str) -> int:
        """Store the episode's transitions, then run ``steps`` critic updates in a
        background thread; returns the episode's number at once."""
        if not is_int(steps) or not 0 <= steps <= MAX_TRAIN_STEPS:
            raise Refused(
                protocol.BAD_ARGUMENT,
                f"train takes a number of critic updates in 0.."
                f"{MAX_TRAIN_STEPS}, got {show(steps)}",
            )
        self.report_error()
        state = self._state
        with state.lock:
            rec = state.record
            if rec is None:
                raise Refused(
                    protocol.WRONG_STATE,
                    f"{self.state_words()}; call start_episode first",
                )
            self._owners.check(rec, "train", caller)
            if rec.trained:
                raise Refused(
                    protocol.WRONG_STATE,
                    f"state '{phase(rec, self.training)}': episode {rec.number} was "
                    "already handed to train; call start_episode for the next episode",
                )
            episode = rec.number
            arrays = rec.arrays(self._rewards)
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
            write_npz(self._run_dir / "episodes" / f"episode_{episode:04d}.npz", arrays)
            if self._on_recorded is not None:
                self._on_recorded(episode)
            state.key, k_train = jax.random.split(state.key)
            rec.trained = True
            summary = {
                "episode": episode,
                "steps": steps,
                "transitions": len(transitions.reward),
                "cd_mean": mean(arrays["unfiltered_state"][:, 0]),
                "cl_mean": mean(arrays["unfiltered_state"][:, 1]),
                "return": float(np.sum(arrays["reward"], dtype=np.float64)),
            }
            worker = threading.Thread(
                target=self._work,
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

    def _work(self, transitions, key, summary):
        t0 = time.perf_counter()
        episode, steps = summary["episode"], summary["steps"]
        state, stored = self._state, False
        try:
            buffer = state.buffer
            if len(transitions.reward):
                buffer = self._store(buffer, transitions)
            with state.lock:
                # Stored transitions are real tank data: keep them even if the
                # updates fail below.
                state.buffer, state.episode = buffer, episode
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
                agent = state.params
                for i, n in enumerate(chunks(steps, UPDATE_CHUNK)):
                    agent, metrics = self.update(
                        agent, buffer, jax.random.fold_in(key, i), n, self._hp
                    )
                    losses.append(np.asarray(metrics["critic_loss"], np.float64))
                    done += n
                with state.lock:
                    state.params = agent
            loss = float(np.concatenate(losses).mean()) if losses else math.nan
            wall = time.perf_counter() - t0
            row = dict(
                summary,
                updates=done,
                buffer=size,
                critic_loss=loss,
                wall_s=round(wall, 4),
            )
            append_metrics(self._run_dir / "metrics.csv", row)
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
            with state.lock:
                self._error = message


def chunks(total: int, size: int):
    """``total`` split into parts of ``size`` and one remainder."""
    full, rest = divmod(total, size)
    yield from (size for _ in range(full))
    if rest:
        yield rest


def mean(x: np.ndarray) -> float:
    return float(np.mean(x, dtype=np.float64)) if len(x) else math.nan
