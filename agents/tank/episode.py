"""The record of one protocol A episode, and the words for the agent's state.

Fan et al. (arXiv 2003.03419, Sec. 4): per control tick the measured and filtered
``(Cd, Cl)`` and the action sent; after the tow the record's transitions go to the
replay buffer, the reward ``r_i = r(s_{i+1}, a_i)`` following the action.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable
from typing import Any

import numpy as np

#: The payload kinds of protocol A: "Cl_Cd" strings, or voltage lists.
MODES = ("string", "voltage")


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


class Rewards:
    """``r(s_{i+1}, a_i)`` per transition of a record (``programs.rewards``), on
    the host: ``Rewards(rewards, env_params)(next_obs, action)``."""

    def __init__(self, rewards: Callable, env_params: Any):
        self._rewards, self._env_params = rewards, env_params

    def __call__(self, next_obs: np.ndarray, action: np.ndarray) -> np.ndarray:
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
            self._env_params,
        )
        return np.asarray(r)[:n]


def phase(rec: Episode | None, training: bool) -> str:
    """``idle`` (no episode since init/restore), ``running``, ``training`` (the
    episode was handed to train, whose updates run in the background) or
    ``trained``."""
    if rec is None:
        return "idle"
    if not rec.trained:
        return "running"
    return "training" if training else "trained"


def state_words(rec: Episode | None, training: bool) -> str:
    """The state for a fault: the real one, with the episode it concerns."""
    now = phase(rec, training)
    if rec is None:
        return "state 'idle': no episode has started since the last init/restore"
    if now == "running":
        return f"state 'running': episode {rec.number} runs ({rec.steps} steps)"
    background = (
        ", whose updates run in the background"
        if now == "training"
        else ", whose updates are done"
    )
    return f"state '{now}': episode {rec.number} was handed to train{background}"
