"""One client per episode: the guard of protocol A's episodes (docs/tank_protocol.md,
"Episode ownership").

An episode belongs to the caller that started it (``Episode.owner``:
``jaxflow.tank.rpc.caller()``, the client's ``X-Jaxflow-Client`` id or else its
address). Another caller's ``act``, ``train`` or ``save_eval`` while it lasts is
refused (WRONG_STATE, naming the owner and the episode). Another caller's
``start_episode``, ``fresh`` or ``restore`` would end the episode under its owner's
feet, so they are refused too while it is unfinished (neither handed to ``train``
nor saved by ``save_eval``) and its owner was heard from within
:data:`OWNER_SILENCE_S`; after that silence the owner is taken to be gone and the
caller takes over. A single client is never refused by this rule.
"""

from __future__ import annotations

import time

from agents.tank.episode import Episode
from agents.tank.refusal import Refused
from jaxflow.tank import protocol

#: Seconds of silence after which another client may take over an unfinished episode
#: (``start_episode``, ``init``, ``restore``): a lab asks at 10 Hz during a tow, so
#: 30 s of silence means its program is gone (crashed, restarted under a new id).
OWNER_SILENCE_S = 30.0


class Ownership:
    """The guard of one agent's episodes; ``silence_s`` is its
    :data:`OWNER_SILENCE_S` (a test shortens it)."""

    def __init__(self, silence_s: float = OWNER_SILENCE_S):
        self.silence_s = silence_s

    def check(self, rec: Episode | None, method: str, caller: str) -> None:
        """Refuse ``method`` on the episode ``rec`` to another caller than its owner;
        the owner is heard from now."""
        if rec is not None and rec.owner != caller:
            raise Refused(
                protocol.WRONG_STATE,
                f"{method}: episode {rec.number} belongs to another client "
                f"({rec.owner}), not to {caller}; an episode belongs to the client "
                "that called start_episode",
            )
        if rec is not None:
            rec.last_seen = time.monotonic()

    def check_takeover(self, rec: Episode | None, method: str, caller: str) -> None:
        """Refuse ``method`` (which ends the episode ``rec``) to another caller
        while that episode is unfinished and its owner is not silent."""
        if rec is None or rec.owner == caller or rec.trained or rec.saved:
            return
        silent = time.monotonic() - rec.last_seen
        if silent < self.silence_s:
            raise Refused(
                protocol.WRONG_STATE,
                f"{method}: episode {rec.number} of another client ({rec.owner}) is "
                f"in progress ({rec.steps} steps, last request {silent:.1f} s ago), "
                f"not {caller}'s to end; it is taken over after "
                f"{self.silence_s:g} s of its owner's silence",
            )
