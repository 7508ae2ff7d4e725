"""The checkpoints of a protocol A agent, and its evaluation records.

Under ``run_dir``: ``checkpoints/episode_KKKK/`` (``save``: agent, buffer, key and
counter; ``agents.checkpoint``, atomic), restored by ``restore`` (a missing or
unfitting checkpoint is refused, never a fresh agent), and ``eval/
episode_EEEE_R.npz`` (``save_eval``, an evaluation run, Fan et al. Sec. 4).
"""

from __future__ import annotations

import dataclasses
import logging
import re
from pathlib import Path

from agents import checkpoint
from agents.tank.config import ServeConfig
from agents.tank.episode import Rewards
from agents.tank.files import write_npz
from agents.tank.ownership import Ownership
from agents.tank.refusal import Refused, is_int, show
from agents.tank.state import AgentState
from agents.tank.training import Trainer
from jaxflow.tank import protocol

log = logging.getLogger("agents.serve")


class CheckpointStore:
    """The checkpoints and evaluation records of one agent's ``state`` under
    ``run_dir``; ``trainer``'s running training is waited for before a save or a
    restore. Nothing is written until a method writes it."""

    def __init__(
        self,
        config: ServeConfig,
        run_dir: str | Path,
        state: AgentState,
        owners: Ownership,
        trainer: Trainer,
        rewards: Rewards,
    ):
        self.config = config
        self._run_dir = Path(run_dir)
        self._state, self._owners = state, owners
        self._trainer, self._rewards = trainer, rewards

    @property
    def run_dir(self) -> Path:
        return self._run_dir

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

    def save(self) -> Path:
        """Checkpoint agent, buffer, key and counter as episode ``k`` (the number of
        episodes trained), after a running training has finished; returns the
        checkpoint's folder."""
        self._trainer.settle()
        state = self._state
        with state.lock:
            k = state.episode
            directory = self.checkpoint_dir(k)
            meta = {
                "episode": k,
                "buffer_size": int(state.buffer.size),
                "critic_updates": int(state.params.step),
                "config": dataclasses.asdict(self.config),
            }
            checkpoint.save(directory, state.tree(), metadata=meta)
        log.info("saved episode %d to %s", k, directory)
        return directory

    def save_eval(self, episode: int, repeat: int, *, caller: str = "local") -> Path:
        """Write the current record to ``eval/episode_EEEE_R.npz`` (an evaluation
        run, Fan et al. Sec. 4); only the episode's owner may. Returns the path."""
        state = self._state
        for name, value in (("episode", episode), ("repeat", repeat)):
            if not is_int(value) or value < 0:
                raise Refused(
                    protocol.BAD_ARGUMENT,
                    f"save_eval takes integers episode, repeat >= 0; "
                    f"{name} is {show(value)}",
                )
        self._trainer.report_error()
        with state.lock:
            if state.record is None:
                raise Refused(
                    protocol.WRONG_STATE,
                    f"{self._trainer.state_words()}: nothing has been recorded; "
                    "call start_episode first",
                )
            self._owners.check(state.record, "save_eval", caller)
            arrays = state.record.arrays(self._rewards)
            path = self._run_dir / "eval" / f"episode_{episode:04d}_{repeat}.npz"
            write_npz(path, arrays)
            state.record.saved = True
        log.info(
            "saved the evaluation record (%d steps) to %s", len(arrays["action"]), path
        )
        return path

    def restore(self, k: int, *, caller: str = "local") -> None:
        """Restore the agent, buffer, key and counter saved as episode ``k`` (a
        missing or unfitting checkpoint is refused, never a fresh agent); ends any
        episode."""
        if not is_int(k) or k < 0:
            raise Refused(
                protocol.BAD_ARGUMENT,
                f"restore takes an episode number >= 0, got {show(k)}",
            )
        state = self._state
        with state.lock:  # before the folder: refused whatever it holds
            self._owners.check_takeover(state.record, "restore", caller)
        self._trainer.settle()
        directory = self.checkpoint_dir(k)
        if not checkpoint.exists(directory):
            have = self.saved_episodes()
            held = ", ".join(map(str, have)) if have else "none"
            raise Refused(
                protocol.BAD_ARGUMENT,
                f"no checkpoint for episode {k} in {directory.parent}: it holds "
                f"episodes {held}",
            )
        with state.lock:
            # Again: it may have changed.
            self._owners.check_takeover(state.record, "restore", caller)
            try:
                tree = checkpoint.restore(directory, state.tree())
            except ValueError as err:
                saved = checkpoint.read_metadata(directory).get("config", {})
                raise Refused(
                    protocol.BAD_ARGUMENT,
                    f"checkpoint {directory} does not fit this server's agent "
                    f"(saved with {show(saved, 200)}): {err}",
                ) from err
            state.params, state.buffer = tree["agent"], tree["buffer"]
            state.key, state.episode = tree["key"], int(tree["episode"])
            state.record = None
        log.info(
            "restored episode %d from %s (buffer %d)",
            k,
            directory,
            int(state.buffer.size),
        )
