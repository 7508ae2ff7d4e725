"""The physical towing tank behind the flow task's interface (protocol T client).

Fan et al. (arXiv 2003.03419, Sec. 4) train TD3 on a real tank: a 40 s tow at
U = 0.2 m/s whose first 4 s hold the cylinders still, 10 Hz control, forces from a
1000 Hz sensor averaged over each control interval, then a reset pause while the
carriage returns. Here the tank (a lab's program, or ``jaxflow.tank``)
is an XML-RPC server speaking protocol T of ``docs/tank_protocol.md``, and
:class:`TankEnv` is a gymnax-style environment whose ``reset`` and ``step`` reach it
through ``jax.experimental.io_callback`` (ordered), so the trainer's jitted acting
code (``agents.trainer``) drives the tank as it drives the simulation.

* ``reset`` starts a tow (``tank.start_episode``, which waits while the carriage
  returns) and steps the still part with zero rotation; its observation is the last
  still interval's (Cd, Cl). The episode is the live part less a spare second:
  ``(tow_s - still_s - spare_s) * control_hz`` actions (350 of the paper's 360). The
  tank owns the clock, so a step that arrives after its tick loses that interval
  (the last command runs on); the spare keeps such a tow at the trainer's fixed
  length. After the last action ``tank.end_episode`` sends the carriage back; the
  critic updates then run while it returns.
* The callbacks never raise: an exception inside an ``io_callback`` kills the whole
  compiled run with an opaque ``INTERNAL`` error (measured with jax 0.10). They
  return a status with the result; a failed step marks ``info["failed"]``, the rest
  of the episode answers without the tank, and the trainer raises
  :meth:`TankEnv.failure_error` (a :class:`TankAborted` or :class:`TankLinkLost`)
  after the call, before the episode is stored.
* The callbacks return exactly the declared dtypes and shapes and never call JAX.
* An ordered ``io_callback`` cannot be vmapped, and there is one tank: a batch of
  one passes (the trainer's seed axis with one seed); a larger batch is refused
  with a message that says so.
* Connection loss: each call is retried with exponential backoff on connection
  errors, then the step fails with :class:`TankLinkLost`; restarting the run with
  ``--resume`` continues from the last checkpoint.
* ``offline()``: inside it the callbacks answer without the tank, so
  ``agents.trainer.precompile`` compiles the programs before the first tow (a
  compile after the reset would let the watchdog abort the tow).

Rewards are the simulation's (``jaxflow.envs.cylinders.reward``) on the measured
coefficients, with the tank's ``eps_max`` (3.66) and ``C_f`` (0.0097).
"""

from __future__ import annotations

import contextlib
import http.client
import math
import time
import xmlrpc.client
from collections.abc import Callable
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax.custom_batching import custom_vmap
from jax.experimental import io_callback

from jaxflow import paper
from jaxflow.envs.cylinders import (
    Box,
    EnvParams,
    reward,
    sanitise_action,
)
from jaxflow.tank import protocol, rpc

#: Status codes a callback returns (0: fine).
OK, ABORTED, LINK_LOST, REFUSED, SHORT_TOW = 0, 1, 2, 3, 4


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
    """Protocol T calls with retries: the host side of :class:`TankEnv`.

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


class TankState(NamedTuple):
    k: jnp.ndarray  # live actions taken in this tow
    failed: jnp.ndarray  # the tow failed; the rest answers without the tank


class TankEnv:
    """A gymnax-style environment over a protocol T tank; see the module docstring.

    ``one_action``: the power task's single action a, eps2 = a eps_max = -eps1.
    ``on_step(k, cd, cl)`` is called on the host after every live step (progress).
    """

    def __init__(
        self,
        client: TankClient,
        *,
        one_action: bool = False,
        on_step: Callable | None = None,
        spare_s: float = 1.0,
    ):
        self.client = client
        self.facts = client.info()
        f = self.facts
        self.control_dt = 1.0 / float(f["control_hz"])
        live = (float(f["tow_s"]) - float(f["still_s"])) * float(f["control_hz"])
        if not (math.isfinite(spare_s) and spare_s >= 0):
            raise ValueError(f"spare_s must be finite and >= 0, got {spare_s!r}")
        # A short test tow keeps at least half its live part.
        spare = min(int(round(spare_s * float(f["control_hz"]))), int(live) // 2)
        self.n_live = int(round(live))
        self.n_actions = self.n_live - spare
        if self.n_actions < 1:
            raise ValueError(f"the tank's tow has no live part: {f}")
        self.one_action = one_action
        self.on_step = on_step
        self._dry = False
        self._failed: TankError | None = None
        self._towing = False
        self._lease: str | None = None  # the tow's lease, where the tank gave one
        self._episodes = 0
        #: One record per tow (host wall times): when start_episode was called,
        #: when the tow started and ended, and how it ended.
        self.tows: list[dict] = []
        self._tank = self._tank_primitive()

    # -- gymnax-style interface ------------------------------------------------------
    @property
    def name(self) -> str:
        return f"Tank-{self.client.url}"

    @property
    def default_params(self) -> EnvParams:
        f = self.facts
        d_ratio = float(f["d"]) / float(f["D"])
        re_small = float(f["U"]) * float(f["d"]) / 1.0e-6  # water, nu = 1e-6 m^2/s
        c_f = paper.skin_friction_coefficient(
            re_small if re_small > 0 else paper.TANK_RE_SMALL
        )
        return EnvParams(eps_max=float(f["eps_max"]), c_f=c_f, d_ratio=d_ratio)

    @property
    def num_actions(self) -> int:
        return 1 if self.one_action else 2

    def action_space(self, params=None) -> Box:
        return Box(-1.0, 1.0, (self.num_actions,), jnp.float32)

    def observation_space(self, params=None) -> Box:
        return Box(-jnp.inf, jnp.inf, (2,), jnp.float32)

    def reset(self, key, params: EnvParams | None = None):
        out = io_callback(
            self._reset_host,
            (
                jax.ShapeDtypeStruct((2,), jnp.float32),
                jax.ShapeDtypeStruct((), jnp.int32),
            ),
            ordered=True,
        )
        obs, status = out
        return obs, TankState(jnp.int32(0), status != OK)

    def step(self, key, state: TankState, action, params: EnvParams | None = None):
        params = self.default_params if params is None else params
        action, n_clipped = sanitise_action(action, self.num_actions, jnp.float32)
        eps = self.rotation_rates(action, params)
        a12 = eps / params.eps_max
        obs, t, live, done, status = self._tank(a12, state.k)
        failed = state.failed | (status != OK)
        obs = jnp.where(failed, 0.0, obs)
        cd, cl = obs[0], obs[1]
        r = jnp.where(failed, 0.0, reward(cd, cl, eps, params))
        k = state.k + 1
        info = {
            "cd": cd,
            "cl": cl,
            "eps": eps,
            "n_clipped": n_clipped,
            "failed": failed,
            "status": status,
            "live": live,
            "t": t,
        }
        truncated = (k >= self.n_actions) & ~failed
        return obs, TankState(k, failed), r, failed, truncated, info

    def rotation_rates(self, action, params: EnvParams):
        if self.one_action:
            e2 = action[0] * params.eps_max
            return jnp.stack([-e2, e2])
        return action * params.eps_max

    def coefficients_from_obs(self, obs):
        return obs[0], obs[1]

    def reward_from_obs(self, obs, eps, params: EnvParams):
        return reward(obs[0], obs[1], eps, params)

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

    # -- the trainer's hooks -------------------------------------------------------
    @contextlib.contextmanager
    def offline(self):
        """Answer every call without the tank (zeros), to compile before a tow
        (the trainer's ``offline`` hook, ``agents.trainer.precompile``)."""
        self._dry = True
        try:
            yield
        finally:
            self._dry = False

    def failure_error(self, *, seed, episode, step, t) -> TankError:
        err = self._failed or TankAborted("the tow failed for an unrecorded reason")
        where = f" (episode {episode}, live step {step})"
        out = type(err)(
            f"{err}{where}; the episode was not stored and the last checkpoint stands",
            seed=seed,
            episode=episode,
            step=step,
            t=t,
        )
        return out

    # -- host side (never raises: a status goes back with the result) -------------
    def _leased(self, *args) -> tuple:
        """``args`` and the tow's lease, where the tank gave one (protocol T, "One
        client per tow"); a tank that gives none gets the table's arguments."""
        return args if self._lease is None else (*args, self._lease)

    def _fail(self, err: TankError, status: int) -> int:
        if self._failed is None:
            self._failed = err
            if self.tows and "ended" not in self.tows[-1]:
                self.tows[-1].update(ended=time.time(), status=str(err))
        if self._towing:  # best effort: send the carriage back, motors off
            self._towing = False
            with contextlib.suppress(Exception):
                self.client.call("tank.end_episode", *self._leased())
        self._lease = None
        return status

    def _reset_host(self):
        zeros = np.zeros(2, np.float32)
        if self._dry:
            return zeros, np.int32(OK)
        self._failed = None
        try:
            if self._towing:  # a tow left running (an aborted episode)
                self._towing = False
                with contextlib.suppress(xmlrpc.client.Fault):
                    self.client.call("tank.end_episode", *self._leased())
            self._lease = None
            called = time.time()
            started = self.client.call("tank.start_episode", slow=True)
            self._towing = True  # before the checks: a bad reply still ends the tow
            episode, self._lease = protocol.check_start_reply(started)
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
                    self.client.call("tank.step", *self._leased(0.0, 0.0))
                )
                obs = np.asarray([out["cd"], out["cl"]], np.float32)
                if out["t"] >= still - 0.5 * self.control_dt or out["done"]:
                    break
            if out["done"] or out["live"] and out["t"] > still + 0.5 * self.control_dt:
                return zeros, np.int32(
                    self._fail(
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
            return zeros, np.int32(self._fail(err, LINK_LOST))
        except xmlrpc.client.Fault as err:
            return zeros, np.int32(
                self._fail(TankAborted(f"the tank refused the reset: {err}"), ABORTED)
            )
        except Exception as err:  # noqa: BLE001 - reported by the host after the call
            return zeros, np.int32(
                self._fail(
                    TankAborted(f"reset failed: {type(err).__name__}: {err}"), REFUSED
                )
            )

    def _step_host(self, a12, k):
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

        if self._dry:
            return result(zeros, (k + 1) * self.control_dt, True, False, OK)
        if self._failed is not None:
            return result(zeros, 0.0, False, True, ABORTED)
        a1, a2 = (float(x) for x in np.asarray(a12, np.float64))
        try:
            out = protocol.check_step_reply(
                self.client.call("tank.step", *self._leased(a1, a2))
            )
            obs = np.asarray([out["cd"], out["cl"]], np.float32)
            if not np.all(np.isfinite(obs)):  # finite doubles beyond float32
                raise ValueError(f"the tank sent non-finite forces {out}")
            last = k + 1 >= self.n_actions
            if out["done"] and not last:
                status = self._fail(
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
                self._towing = False
                ended = self.client.call("tank.end_episode", *self._leased())
                self._lease = None
                self._episodes = int(ended.get("episode", self._episodes + 1))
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
            return result(zeros, 0.0, False, True, self._fail(err, LINK_LOST))
        except xmlrpc.client.Fault as err:
            code = ABORTED if err.faultCode == protocol.ABORTED else REFUSED
            return result(
                zeros,
                0.0,
                False,
                True,
                self._fail(TankAborted(f"the tank refused step {k + 1}: {err}"), code),
            )
        except Exception as err:  # noqa: BLE001 - reported by the host after the call
            return result(
                zeros,
                0.0,
                False,
                True,
                self._fail(
                    TankAborted(f"step {k + 1}: {type(err).__name__}: {err}"), REFUSED
                ),
            )

    def _tank_primitive(self):
        shapes = (
            jax.ShapeDtypeStruct((2,), jnp.float32),
            jax.ShapeDtypeStruct((), jnp.float32),
            jax.ShapeDtypeStruct((), jnp.bool_),
            jax.ShapeDtypeStruct((), jnp.bool_),
            jax.ShapeDtypeStruct((), jnp.int32),
        )

        @custom_vmap
        def tank(a12, k):
            return io_callback(self._step_host, shapes, a12, k, ordered=True)

        @tank.def_vmap
        def _batched(axis_size, in_batched, a12, k):
            # One tank: the trainer's seed axis of size 1 passes; more is refused.
            if axis_size != 1:
                raise TypeError(
                    f"the tank environment cannot be vmapped over {axis_size} "
                    "environments: an ordered io_callback has no batch rule and "
                    "there is one tank; run seeds one after another (n_seeds = 1)"
                )
            a12 = a12[0] if in_batched[0] else a12
            k = k[0] if in_batched[1] else k
            return jax.tree.map(lambda x: x[None], tank(a12, k)), (True,) * 5

        return tank


def make_tank_env(
    url: str,
    *,
    token: str | None = None,
    one_action: bool = False,
    on_step: Callable | None = None,
    spare_s: float = 1.0,
    **client_options,
) -> TankEnv:
    """A :class:`TankEnv` for the protocol T tank at ``url``."""
    if not math.isfinite(client_options.get("timeout_s", 1.0)):
        raise ValueError("timeout_s must be finite")
    client = TankClient(url, token=token, **client_options)
    return TankEnv(client, one_action=one_action, on_step=on_step, spare_s=spare_s)
