"""Protocol A's other end: the paper's lab client, played against an agent server.

Fan et al. (2020), §2: the lab's program called the agent over XML-RPC at every
control tick with the measured forces, and applied the rotation rates it got back.
:func:`drive_agent` plays that program against any server speaking protocol A of
``docs/tank_protocol.md`` (``agents.serve``, or the published one), with the
surrogate tank's physics; ``python -m jaxflow.tank --drive-agent URL`` runs it.
Unlike the published client, a fault or a malformed reply stops the run with an
:class:`AgentError` instead of silently applying zero rotation.
"""

from __future__ import annotations

import functools
import math
import time
import xmlrpc.client

import numpy as np

from jaxflow import paper
from jaxflow.tank import rpc
from jaxflow.tank.calibration import coefficients_to_volts, example_calibration
from jaxflow.tank.events import EventLog
from jaxflow.tank.protocol import (
    PayloadError,
    TankFacts,
    is_real,
    java_double_str,
    parse_action,
)
from jaxflow.tank.surrogate import DEFAULT_NOISE_STD, TankSurrogate


class AgentError(RuntimeError):
    """The agent server faulted or answered something malformed: the tow stops (the
    published client applied zero rotation instead, silently)."""


def _parse_action(reply, mode: str, where: str) -> tuple[float, float]:
    """The agent's ``[a1, a2]`` (voltage mode) or ``"a1_a2"`` (string mode), checked
    by ``protocol.parse_action``: two finite numbers in [-1, 1], or AgentError
    naming what is wrong."""
    try:
        return parse_action(reply, mode)
    except PayloadError as err:
        raise AgentError(f"{where}: {err}") from None


def _call(proxy, method: str, *args, where: str, wait_s: float = 0.0, token=None):
    """One call; refused connections are retried for ``wait_s`` seconds (a lab
    client started beside its agent server waits while the server compiles). The
    error's text is scrubbed of ``token`` (it goes to the log and the terminal)."""
    deadline = time.monotonic() + wait_s
    while True:
        try:
            return getattr(proxy, method)(*args)
        except ConnectionRefusedError as err:
            if time.monotonic() >= deadline:
                raise AgentError(
                    rpc.scrub(f"{where}: calling {method} failed: {err}", token)
                ) from None
            time.sleep(0.25)
        except xmlrpc.client.Fault as err:
            raise AgentError(
                rpc.scrub(
                    f"{where}: the agent faulted on {method} (code {err.faultCode}): "
                    f"{err.faultString}",
                    token,
                )
            ) from None
        except xmlrpc.client.ProtocolError as err:
            hint = ""
            if err.errcode in (401, 403):
                hint = (
                    " (the token is missing or not the agent's: give it with "
                    "--token-file or JAXFLOW_TOKEN)"
                )
            raise AgentError(
                rpc.scrub(
                    f"{where}: the agent refused {method}: HTTP {err.errcode} "
                    f"{err.errmsg}{hint}",
                    token,
                )
            ) from None
        except OSError as err:
            raise AgentError(
                rpc.scrub(f"{where}: calling {method} failed: {err}", token)
            ) from None


def _expect_true(reply, method: str, where: str) -> None:
    if reply is not True:
        raise AgentError(
            f"{where}: the agent answered {reply!r:.80} to {method}, expected true"
        )


def drive_agent(
    url: str,
    episodes: int,
    *,
    mode: str = "voltage",
    calibration: np.ndarray | None = None,
    updates: int = paper.UPDATES_PER_EPISODE,
    eval_every: int = 0,
    speedup: float = 1.0,
    lockstep: bool = False,
    facts: TankFacts | None = None,
    seed: int = 0,
    noise_std: float = DEFAULT_NOISE_STD,
    resume_from: int | None = None,
    token: str | None = None,
    timeout: float = 600.0,
    log=None,
    on_episode=None,
) -> list[dict]:
    """Play the paper's lab client against a protocol A agent server at ``url``.

    As the published client does: ``init(-1)`` (or ``init(resume_from)``) once; per
    episode ``start_episode(tare)`` (voltage mode: 6 n raw volts with the carriage at
    rest; string mode: -1), the still part without calls, then per live interval
    ``request_stochastic_action(payload)`` (the interval's 6 n raw volts, channel-
    major, or ``"Cl_Cd"`` in Java's number format) and the returned action applied to
    the next interval; then ``train(updates)`` and ``save(0)``. Every ``eval_every``
    training episodes, one deterministic episode (``request_deterministic_action``),
    then ``save_eval(episode, 0)``, ``episode`` being the number of the training
    episode it follows (episodes count from 1, or on from ``resume_from``). Between
    tows the carriage returns for ``facts.reset_s / speedup`` wall seconds;
    ``lockstep`` drops the 10 Hz pacing.

    The physics is a :class:`TankSurrogate`; ``calibration`` (default
    :func:`example_calibration`) must match the agent's. Returns one dict per episode:
    ``episode``, ``kind`` ("train" or "eval"), ``steps``, ``cd``, ``cl`` (means of the
    measured live intervals), ``cd_clean``, ``cl_clean`` (without noise), ``return``
    (the case-I return, sum of ``-sgn(Cd) Cd^2 - 0.1 Cl^2`` of the noiseless forces),
    ``late`` (intervals whose answer came after the next tick) and ``wall`` (s).
    Raises AgentError if the agent faults or answers something malformed.
    """
    facts = TankFacts() if facts is None else facts
    if mode not in ("voltage", "string"):
        raise ValueError(f"mode must be 'voltage' or 'string', got {mode!r}")
    for name, value in (
        ("episodes", episodes),
        ("updates", updates),
        ("eval_every", eval_every),
    ):
        if isinstance(value, bool) or not isinstance(value, int) or value < 0:
            raise ValueError(f"{name} must be an integer >= 0, got {value!r}")
    if not (is_real(speedup) and math.isfinite(speedup) and speedup > 0):
        raise ValueError(f"speedup must be a finite number > 0, got {speedup!r}")
    cal = example_calibration() if calibration is None else np.asarray(calibration)
    coefficients_to_volts(np.zeros((1, 2)), cal, facts)  # a bad matrix fails here
    events = log if isinstance(log, EventLog) else EventLog(log)
    tank = TankSurrogate(facts, seed, noise_std=noise_std)
    sensor_rng = np.random.default_rng([seed, 1])
    # The sensor's zero: a fixed offset per sensor, drifting a little between tows,
    # which is why the lab tares at rest before every tow.
    offset0 = sensor_rng.uniform(-0.5, 0.5, 6)
    proxy = rpc.connect(url, token=token, timeout=timeout)
    call = functools.partial(_call, token=token)
    interval_wall = 0.0 if lockstep else facts.dt / speedup
    results: list[dict] = []

    start = -1 if resume_from is None else int(resume_from)
    # A lab client started beside its agent server waits for it to listen (the
    # server compiles its programs first); any other failure is final.
    resumed = call(proxy, "init", start, where="init", wait_s=min(timeout, 60.0))
    if not isinstance(resumed, bool) or (resume_from is not None and not resumed):
        raise AgentError(
            f"init({start}): the agent answered {resumed!r:.80}; expected "
            + ("true (checkpoint restored)" if resume_from is not None else "a bool")
        )
    events("init", k=start, restored=resumed)

    def one_episode(index: int, deterministic: bool) -> dict:
        kind = "eval" if deterministic else "train"
        where = f"{kind} episode {index}"
        method = (
            "request_deterministic_action"
            if deterministic
            else "request_stochastic_action"
        )
        tank.reset()
        offset = offset0 + sensor_rng.normal(0.0, 0.005, 6)
        if mode == "voltage":
            rest = np.zeros((facts.n_daq, 2))
            tare = coefficients_to_volts(rest, cal, facts, offset)
        else:
            tare = -1
        t_start = time.monotonic()
        _expect_true(
            call(proxy, "start_episode", tare, where=where), "start_episode", where
        )
        events("start_episode", episode=index, kind=kind)
        t0 = time.monotonic()
        command = (0.0, 0.0)
        cds, cls, clean, late = [], [], [], 0
        for k in range(facts.n_intervals):
            live = k >= facts.n_still
            out = tank.advance(*command) if live else tank.advance(0.0, 0.0)
            if live:
                if mode == "voltage":
                    payload = coefficients_to_volts(out["samples"], cal, facts, offset)
                else:
                    payload = (
                        f"{java_double_str(out['cl'])}_{java_double_str(out['cd'])}"
                    )
                at = f"{where}, t = {out['t']:.1f} s"
                reply = call(proxy, method, payload, where=at)
                command = _parse_action(reply, mode, f"{at}: {method}")
                cds.append(out["cd"])
                cls.append(out["cl"])
                clean.append((out["cd_clean"], out["cl_clean"]))
            if interval_wall:
                wait = t0 + (k + 1) * interval_wall - time.monotonic()
                if wait > 0:
                    time.sleep(wait)
                elif live:
                    late += 1
        clean_arr = np.asarray(clean)
        cd_c, cl_c = clean_arr[:, 0], clean_arr[:, 1]
        ret = float(np.sum(-np.sign(cd_c) * cd_c**2 - 0.1 * cl_c**2))
        if deterministic:
            _expect_true(
                call(proxy, "save_eval", index, 0, where=where), "save_eval", where
            )
        else:
            _expect_true(call(proxy, "train", updates, where=where), "train", where)
            _expect_true(call(proxy, "save", 0, where=where), "save", where)
        result = {
            "episode": index,
            "kind": kind,
            "steps": len(cds),
            "cd": float(np.mean(cds)),
            "cl": float(np.mean(cls)),
            "cd_clean": float(cd_c.mean()),
            "cl_clean": float(cl_c.mean()),
            "return": ret,
            "late": late,
            "wall": time.monotonic() - t_start,
        }
        events("end_episode", **result)
        if on_episode is not None:
            on_episode(result)
        return result

    first = True
    try:
        # Numbered as the agent counts its episodes: from 1, or on from the
        # checkpoint resumed; an evaluation carries the number of the training
        # episode it follows.
        done_before = 0 if resume_from is None else int(resume_from)
        for i in range(episodes):
            episode = done_before + i + 1
            plan = [False]
            if eval_every and (i + 1) % eval_every == 0:
                plan.append(True)
            for deterministic in plan:
                if not first:
                    # The carriage returns; the agent trains meanwhile (its next
                    # start_episode waits for the updates to finish).
                    time.sleep(facts.reset_s / speedup)
                first = False
                results.append(one_episode(episode, deterministic))
    except AgentError as err:
        events("fault", message=str(err))
        raise
    finally:
        if not isinstance(log, EventLog):
            events.close()
    return results
