"""What one tank agent holds, shared by its pieces.

The TD3 agent's state (``agents.td3``: networks, optimisers, ``step``), the replay
buffer (``agents.buffer``, kept across episodes), a PRNG key, the episode counter
``k`` (episodes trained) and the record of the current episode; read and written
under ``lock``.
"""

from __future__ import annotations

import dataclasses
import threading
from typing import Any

from agents.tank.episode import Episode


@dataclasses.dataclass
class AgentState:
    """The mutable state of one :class:`agents.tank.agent.TankAgent`."""

    params: Any
    buffer: Any
    key: Any
    episode: int = 0
    record: Episode | None = None
    lock: threading.RLock = dataclasses.field(default_factory=threading.RLock)

    def reset(self, params: Any, buffer: Any, key: Any) -> None:
        """A fresh agent: no episode trained, none recorded."""
        self.params, self.buffer, self.key = params, buffer, key
        self.episode = 0
        self.record = None

    def tree(self) -> dict:
        """What a checkpoint holds."""
        return {
            "agent": self.params,
            "buffer": self.buffer,
            "key": self.key,
            "episode": self.episode,
        }
