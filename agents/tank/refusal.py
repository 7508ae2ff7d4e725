"""What the tank's agent refuses, and the checks its refusals share.

:class:`Refused` carries a fault code of ``jaxflow.tank.protocol``; the protocol A
server (``agents.serve``) answers it as an XML-RPC fault.
"""

from __future__ import annotations

from typing import Any


class Refused(Exception):
    """A call the agent refuses: ``code`` is a fault code of ``jaxflow.tank.protocol``
    (BAD_ARGUMENT, WRONG_STATE, INTERNAL); the message says what was wrong and what
    to do. ``agents.serve`` answers it as an XML-RPC fault."""

    def __init__(self, code: int, message: str):
        super().__init__(message)
        self.code = code


def is_int(value: Any) -> bool:
    """An integer, and not a bool."""
    # XML-RPC booleans arrive as Python bools, which are ints: refuse them.
    return isinstance(value, int) and not isinstance(value, bool)


def show(payload: Any, limit: int = 80) -> str:
    """A short ``repr`` of an argument or a payload for a message."""
    text = repr(payload)
    return text if len(text) <= limit else text[: limit - 3] + "..."
