"""One client's tows on a protocol T tank, run on the host: the tow's lease, its
record (:attr:`TowSession.tows`), the reset through the still part, each live step,
and how a failure ends the tow (docs/tank_protocol.md, protocol T). The methods never
raise: a status code goes back with each result, and :class:`~jaxflow.tank.env.TankEnv`
turns it into its ``failed`` state.
"""

from __future__ import annotations

import contextlib
import time
import xmlrpc.client
from collections.abc import Callable

import numpy as np

from jaxflow.tank import protocol
from jaxflow.tank.client import TankAborted, TankClient, TankError

#: Status codes a callback returns (0: fine).
OK, ABORTED, LINK_LOST, REFUSED, SHORT_TOW = 0, 1, 2, 3, 4


class TowSession:
    """The host side of :class:`~jaxflow.tank.env.TankEnv`: ``reset()`` and
    ``step(a12, k)`` are what its callbacks call. ``dry``: answer without the tank
    (zeros), to compile before a tow."""

    def __init__(
        self,
        client: TankClient,
        facts: dict,
        *,
        n_actions: int,
        n_live: int,
        on_step: Callable | None = None,
    ):
        self.client = client
        self.facts = facts
        self.control_dt = 1.0 / float(facts["control_hz"])
        self.n_actions, self.n_live = n_actions, n_live
        self.on_step = on_step
        self.dry = False
        self.failed: TankError | None = None
        self.towing = False
        self.lease: str | None = None  # the tow's lease, where the tank gave one
        self.episodes = 0
        #: One record per tow (host wall times): when start_episode was called,
        #: when the tow started and ended, and how it ended.
        self.tows: list[dict] = []

    def still_tow(self, late_s: float) -> np.ndarray:
        """One whole tow at zero rotation, on the host (not jitted): the drag of
        every interval ending at ``t >= late_s``, e.g. for Cd0 of eta."""
        started = self.client.call("tank.start_episode", slow=True)
        lease, cd = (), []  # the lease, sent where the tank gave one
        try:
            given = protocol.check_start_reply(started)[1]
            lease = () if given is None else (given,)
            while True:
                out = protocol.check_step_reply(
                    self.client.call("tank.step", 0.0, 0.0, *lease)
                )
                if out["t"] >= late_s - 1e-9 and out["live"]:
                    cd.append(float(out["cd"]))
                if out["done"]:
                    break
        finally:
            with contextlib.suppress(Exception):
                self.client.call("tank.end_episode", *lease)
        if not cd:
            raise ValueError(f"the tow had no live interval after t = {late_s} s")
        return np.asarray(cd)

    def failure_error(self, *, seed, episode, step, t) -> TankError:
        err = self.failed or TankAborted("the tow failed for an unrecorded reason")
        where = f" (episode {episode}, live step {step})"
        out = type(err)(
            f"{err}{where}; the episode was not stored and the last checkpoint stands",
            seed=seed,
            episode=episode,
            step=step,
            t=t,
        )
        return out

    def leased(self, *args) -> tuple:
        """``args`` and the tow's lease, where the tank gave one (protocol T, "One
        client per tow"); a tank that gives none gets the table's arguments."""
        return args if self.lease is None else (*args, self.lease)

    def fail(self, err: TankError, status: int) -> int:
        if self.failed is None:
            self.failed = err
            if self.tows and "ended" not in self.tows[-1]:
                self.tows[-1].update(ended=time.time(), status=str(err))
        if self.towing:  # best effort: send the carriage back, motors off
            self.towing = False
            with contextlib.suppress(Exception):
                self.client.call("tank.end_episode", *self.leased())
        self.lease = None
        return status

    def reset(self):
        zeros = np.zeros(2, np.float32)
        if self.dry:
            return zeros, np.int32(OK)
        self.failed = None
        try:
            if self.towing:  # a tow left running (an aborted episode)
                self.towing = False
                with contextlib.suppress(xmlrpc.client.Fault):
                    self.client.call("tank.end_episode", *self.leased())
            self.lease = None
            called = time.time()
            started = self.client.call("tank.start_episode", slow=True)
            self.towing = True  # before the checks: a bad reply still ends the tow
            episode, self.lease = protocol.check_start_reply(started)
            self.tows.append(
                {
                    "tow": len(self.tows) + 1,
                    "episode": episode,
                    "start_called": called,
                    "started": time.time(),
                }
            )
            still = float(self.facts["still_s"])
            while True:  # the still part: zero rotation until control goes live
                out = protocol.check_step_reply(
                    self.client.call("tank.step", *self.leased(0.0, 0.0))
                )
                obs = np.asarray([out["cd"], out["cl"]], np.float32)
                if out["t"] >= still - 0.5 * self.control_dt or out["done"]:
                    break
            if out["done"] or out["live"] and out["t"] > still + 0.5 * self.control_dt:
                return zeros, np.int32(
                    self.fail(
                        TankAborted(
                            f"the tow went live before the reset finished (t = "
                            f"{out['t']:.2f} s, still part {still} s)"
                        ),
                        SHORT_TOW,
                    )
                )
            if not np.all(np.isfinite(obs)):
                raise ValueError(f"the tank sent non-finite forces {out}")
            return obs, np.int32(OK)
        except TankError as err:
            return zeros, np.int32(self.fail(err, LINK_LOST))
        except xmlrpc.client.Fault as err:
            return zeros, np.int32(
                self.fail(TankAborted(f"the tank refused the reset: {err}"), ABORTED)
            )
        except Exception as err:  # noqa: BLE001 - reported by the host after the call
            return zeros, np.int32(
                self.fail(
                    TankAborted(f"reset failed: {type(err).__name__}: {err}"), REFUSED
                )
            )

    def step(self, a12, k):
        k = int(k)
        zeros = np.zeros(2, np.float32)

        def result(obs, t, live, done, status):
            return (
                np.asarray(obs, np.float32),
                np.float32(t),
                np.bool_(live),
                np.bool_(done),
                np.int32(status),
            )

        if self.dry:
            return result(zeros, (k + 1) * self.control_dt, True, False, OK)
        if self.failed is not None:
            return result(zeros, 0.0, False, True, ABORTED)
        a1, a2 = (float(x) for x in np.asarray(a12, np.float64))
        try:
            out = protocol.check_step_reply(
                self.client.call("tank.step", *self.leased(a1, a2))
            )
            obs = np.asarray([out["cd"], out["cl"]], np.float32)
            if not np.all(np.isfinite(obs)):  # finite doubles beyond float32
                raise ValueError(f"the tank sent non-finite forces {out}")
            last = k + 1 >= self.n_actions
            if out["done"] and not last:
                status = self.fail(
                    TankAborted(
                        f"the tow ended after {k + 1} of {self.n_actions} live steps: "
                        f"more than the {self.n_live - self.n_actions} spare "
                        "intervals were lost to steps arriving late (check the "
                        "link's latency, or raise spare_s)"
                    ),
                    SHORT_TOW,
                )
                return result(zeros, out["t"], False, True, status)
            if last:
                self.towing = False
                ended = self.client.call("tank.end_episode", *self.leased())
                self.lease = None
                self.episodes = int(ended.get("episode", self.episodes + 1))
                if self.tows:
                    self.tows[-1].update(
                        ended=time.time(),
                        status="ok",
                        samples=int(ended.get("samples", -1)),
                    )
            if self.on_step is not None:
                with contextlib.suppress(Exception):
                    self.on_step(k, float(obs[0]), float(obs[1]))
            return result(obs, out["t"], out["live"], out["done"] or last, OK)
        except TankError as err:
            return result(zeros, 0.0, False, True, self.fail(err, LINK_LOST))
        except xmlrpc.client.Fault as err:
            code = ABORTED if err.faultCode == protocol.ABORTED else REFUSED
            return result(
                zeros,
                0.0,
                False,
                True,
                self.fail(TankAborted(f"the tank refused step {k + 1}: {err}"), code),
            )
        except Exception as err:  # noqa: BLE001 - reported by the host after the call
            return result(
                zeros,
                0.0,
                False,
                True,
                self.fail(
                    TankAborted(f"step {k + 1}: {type(err).__name__}: {err}"), REFUSED
                ),
            )
