"""The protocol T link as the agent's side sees it: :class:`TankClient` (every call
with retries, the token kept out of every error text) and the errors a tow ends with
(docs/tank_protocol.md, protocol T).
"""

from __future__ import annotations

import http.client
import time
import xmlrpc.client

from jaxflow.tank import protocol, rpc


class TankError(RuntimeError):
    """A tow failed; the episode was not stored and the last checkpoint stands.

    ``seed``, ``episode`` (1-based) and ``step`` say where, when the trainer raised it.
    """

    def __init__(self, message, seed=None, episode=None, step=None, t=None):
        super().__init__(message)
        self.seed, self.episode, self.step, self.t = seed, episode, step, t


class TankAborted(TankError):
    """The tank aborted the tow (watchdog, emergency stop) or refused a call."""


class TankLinkLost(TankError):
    """The tank did not answer after the retries."""


class TankClient:
    """Protocol T calls with retries, for :class:`~jaxflow.tank.env.TankEnv`.

    Connection errors (refused, reset, timed out) and a busy tank (HTTP 503: all its
    connections taken) are retried ``retries`` times with exponential backoff from
    ``backoff_s``; an XML-RPC fault is the tank's answer and is not retried; any
    other HTTP refusal (401: not the tank's token) is a :class:`TankLinkLost` at
    once. ``start_timeout_s`` bounds ``tank.start_episode``, which waits for the
    carriage to return. The token travels in a header only (``rpc.connect``), and
    every error text is scrubbed of it (``rpc.scrub``): errors end up in run
    folders.
    """

    def __init__(
        self,
        url: str,
        *,
        token: str | None = None,
        timeout_s: float = 10.0,
        start_timeout_s: float = 600.0,
        retries: int = 4,
        backoff_s: float = 0.25,
    ):
        if retries < 0 or backoff_s < 0 or timeout_s <= 0:
            raise ValueError("retries, backoff_s must be >= 0 and timeout_s > 0")
        self._proxy = rpc.connect(url, token=token, timeout=timeout_s)
        self._slow = rpc.connect(url, token=token, timeout=start_timeout_s)
        self.url = url  # checked by rpc.connect: no credentials in it
        self.retries, self.backoff_s = int(retries), float(backoff_s)
        self._token = token or None

    def _scrub(self, text: str) -> str:
        return rpc.scrub(text, self._token)

    def call(self, method: str, *args, slow: bool = False):
        proxy = self._slow if slow else self._proxy
        delay, last = self.backoff_s, None
        for attempt in range(self.retries + 1):
            try:
                return getattr(proxy, method)(*args)
            except xmlrpc.client.Fault:
                raise
            except xmlrpc.client.ProtocolError as err:
                if not rpc.is_busy(err):
                    hint = ""
                    if err.errcode in (401, 403):
                        hint = (
                            ": the token is missing or not the tank's; give it with "
                            "--token-file or JAXFLOW_TOKEN"
                        )
                    raise TankLinkLost(
                        self._scrub(
                            f"lost the tank at {self.url}: it refused {method} "
                            f"(HTTP {err.errcode} {err.errmsg}{hint}); restart the "
                            "run with --resume to go on from the last checkpoint"
                        )
                    ) from None
                last = err
            except (OSError, http.client.HTTPException) as err:  # incl. timeouts
                last = err
            if attempt < self.retries:
                time.sleep(delay)
                delay *= 2
        raise TankLinkLost(
            self._scrub(
                f"lost the tank at {self.url}: {method} failed {self.retries + 1} "
                f"times ({type(last).__name__}: {last}); restart the run with "
                "--resume to go on from the last checkpoint"
            )
        )

    def info(self) -> dict:
        try:
            return protocol.check_info(self.call("tank.info"))
        except protocol.PayloadError as err:
            raise ValueError(f"the tank at {self.url}: {err}") from None
