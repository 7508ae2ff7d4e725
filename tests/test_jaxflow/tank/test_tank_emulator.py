"""The protocol T emulator (``jaxflow.tank.emulator``): the tank's state machine
in-process, and real emulator servers in subprocesses driven through
``jaxflow.tank.rpc`` as the agent's environment drives them
(``docs/tank_protocol.md``): lockstep and paced tows, wrong-order calls, refused
actions, the emergency stop, the watchdog, hostile bodies, and one client per tow
(the lease).
"""

from __future__ import annotations

import contextlib
import http.client
import json
import math
import secrets
import threading
import time
import xmlrpc.client

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from tank_testing import FUZZ, emulator, fault_of, read_log

from jaxflow.tank import emulator as te
from jaxflow.tank import protocol, rpc
from jaxflow.tank import protocol as tp
from jaxflow.tank.env import make_tank_env
from jaxflow.tank.session import REFUSED
from jaxflow.tank.tow import LEASE_FORM

INFO_NUMBERS = protocol.TANK_INFO_FIELDS[1:]


# -- helpers -------------------------------------------------------------------------


def fresh_tow(proxy) -> int:
    """End whatever tow a shared server is in, then start one."""
    with contextlib.suppress(xmlrpc.client.Fault):
        proxy.tank.end_episode()
    return proxy.tank.start_episode()["episode"]


@pytest.fixture(scope="module")
def lockstep_server(tmp_path_factory):
    """One lockstep emulator shared by the tests that tolerate each other's tows."""
    log = tmp_path_factory.mktemp("tank") / "events.jsonl"
    with emulator(
        "--lockstep",
        "--reset-s",
        "0.2",
        "--watchdog-s",
        "30",
        "--sensor-noise",
        "0.1",
        "--log",
        str(log),
    ) as url:
        yield url, log


@pytest.fixture(scope="module")
def paced_server(tmp_path_factory):
    """A paced emulator at speedup 5 (20 ms intervals, a 60 ms watchdog), short tows."""
    log = tmp_path_factory.mktemp("tank_paced") / "events.jsonl"
    with emulator(
        "--speedup",
        "5",
        "--tow-s",
        "2",
        "--still-s",
        "0.5",
        "--reset-s",
        "0.5",
        "--log",
        str(log),
    ) as url:
        yield url, log


# -- the emulator in-process ---------------------------------------------------------


@pytest.fixture
def live_emulator():
    """Lockstep, live from the first interval, a tow far longer than any test."""
    emu = te.TankEmulator(
        tp.TankFacts(still_s=0.0, tow_s=1e4, reset_s=0.0),
        lockstep=True,
        watchdog_s=600.0,
        noise_std=0.0,
    )
    emu.tank_start_episode()
    yield emu
    emu.close()


ARG = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True),
    st.floats(-1, 1),
    st.integers(-3, 3),
    st.integers(-(10**30), 10**30),
    st.booleans(),
    st.text(max_size=3),
    st.none(),
    st.binary(max_size=3).map(xmlrpc.client.Binary),
    st.lists(st.floats(-1, 1), max_size=2),
    st.dictionaries(st.text(max_size=2), st.floats(-1, 1), max_size=2),
)


@FUZZ
@given(args=st.lists(ARG, min_size=0, max_size=3))
def test_tank_step_argument_checks_fuzzed(live_emulator, args):
    emu = live_emulator
    before = emu.motors
    t_before = emu.tow.k
    valid = len(args) == 2 and all(
        isinstance(a, int | float)
        and not isinstance(a, bool)
        and math.isfinite(a)
        and -1 <= a <= 1
        for a in args
    )
    try:
        out = emu.tank_step(*args)
    except xmlrpc.client.Fault as err:
        assert err.faultCode == protocol.BAD_ARGUMENT and not valid, err
        assert "tank.step" in err.faultString
        assert emu.motors == before  # the last valid command is kept
        assert emu.tow.k == t_before  # a refused call does not advance time
        return
    assert valid, f"accepted {args!r}"
    assert emu.motors == (float(args[0]), float(args[1]))
    assert set(out) == {"t", "cd", "cl", "live", "done"}
    assert type(out["t"]) is float and type(out["cd"]) is float
    assert type(out["live"]) is bool and type(out["done"]) is bool


def test_in_process_server_returns_plain_types():
    emu = te.TankEmulator(
        tp.TankFacts(tow_s=0.5, still_s=0.2, reset_s=0.0), lockstep=True
    )
    serving = te.serve(emu)
    try:
        proxy = rpc.connect(serving.url)
        started = proxy.tank.start_episode()
        # The struct of the table, and the lease a tank may add (docs/tank_protocol.md).
        assert started["episode"] == 1 and set(started) == {"episode", "lease"}
        assert type(started["lease"]) is str
        outs = [proxy.tank.step(0.25, -0.25) for _ in range(5)]
        assert [o["live"] for o in outs] == [False, False, True, True, True]
        assert outs[-1]["done"] and outs[-1]["t"] == pytest.approx(0.5)
        assert proxy.tank.end_episode() == {"episode": 1, "samples": 500}
        assert emu.motors == (0.0, 0.0)
    finally:
        serving.close()


def test_in_process_start_episode_blocks_while_the_carriage_returns():
    facts = tp.TankFacts(tow_s=0.2, still_s=0.1, reset_s=0.3)
    emu = te.TankEmulator(facts, lockstep=True)
    try:
        emu.tank_start_episode()
        emu.tank_end_episode()
        assert emu.state == "returning"
        t0 = time.monotonic()
        assert emu.tank_start_episode()["episode"] == 2
        assert 0.25 <= time.monotonic() - t0 < 2.0
    finally:
        emu.close()


class _FailingBackend:
    def reset(self):
        pass

    def advance(self, x1, x2):
        raise RuntimeError("the flow blew up")


def test_a_failing_backend_aborts_the_tow():
    emu = te.TankEmulator(tp.TankFacts(), _FailingBackend(), lockstep=True)
    try:
        emu.tank_start_episode()
        err = fault_of(emu.tank_step, 0.0, 0.0)
        assert err.faultCode == protocol.ABORTED and "blew up" in err.faultString
        assert emu.state == "aborted"
        assert emu.tank_end_episode()["samples"] == 0
    finally:
        emu.close()


# -- the emulator server, lockstep ---------------------------------------------------


def test_whole_tow(lockstep_server):
    url, log = lockstep_server
    proxy = rpc.connect(url)
    info = proxy.tank.info()
    assert info["protocol"] == "T1"
    for name in INFO_NUMBERS:
        assert type(info[name]) is float, name
    assert (info["control_hz"], info["daq_hz"], info["eps_max"]) == (10.0, 1000.0, 3.66)
    assert (info["still_s"], info["tow_s"]) == (4.0, 40.0)
    assert info["L"] == pytest.approx(9 * info["D"])
    episode = fresh_tow(proxy)
    outs = []
    while True:
        out = proxy.tank.step(-1.0, 1.0)
        outs.append(out)
        assert len(outs) <= 400
        if out["done"]:
            break
    assert len(outs) == 400
    live = [o["live"] for o in outs]
    assert not any(live[:40]) and all(live[40:])
    assert sum(live) == (40.0 - 4.0) * 10.0
    np.testing.assert_allclose([o["t"] for o in outs], np.arange(1, 401) / 10.0)
    assert outs[-1]["t"] == 40.0
    # The rotation works once live: Cd falls from 1.171 toward Cd* = 0.72.
    cd = np.array([o["cd"] for o in outs])
    assert cd[10:40].mean() == pytest.approx(1.171, abs=0.1)
    assert cd[200:].mean() == pytest.approx(0.72, abs=0.1)
    after = proxy.tank.step(0.0, 0.0)
    assert after["done"] and not after["live"]
    err = fault_of(proxy.tank.start_episode)
    assert err.faultCode == protocol.WRONG_STATE and "finished" in err.faultString
    assert proxy.tank.end_episode() == {"episode": episode, "samples": 40000}
    events = [e["event"] for e in read_log(log)]
    assert {"start_episode", "live", "end_episode"} <= set(events)


def test_wrong_order_calls_name_the_state(lockstep_server):
    url, _ = lockstep_server
    proxy = rpc.connect(url)
    fresh_tow(proxy)
    proxy.tank.end_episode()
    err = fault_of(proxy.tank.step, 0.0, 0.0)  # the carriage is returning (0.2 s)
    assert err.faultCode == protocol.WRONG_STATE and "returning" in err.faultString
    t0 = time.monotonic()
    proxy.tank.start_episode()  # waits for the carriage
    assert time.monotonic() - t0 > 0.05
    err = fault_of(proxy.tank.start_episode)
    assert err.faultCode == protocol.WRONG_STATE and "towing" in err.faultString
    proxy.tank.end_episode()
    time.sleep(0.3)
    err = fault_of(proxy.tank.step, 0.0, 0.0)
    assert err.faultCode == protocol.WRONG_STATE and "idle" in err.faultString
    err = fault_of(proxy.tank.end_episode)
    assert err.faultCode == protocol.WRONG_STATE and "idle" in err.faultString
    err = fault_of(proxy.tank.info, 1)
    assert err.faultCode == protocol.BAD_ARGUMENT


def test_bad_actions_are_refused_and_the_tow_goes_on(lockstep_server):
    url, _ = lockstep_server
    proxy = rpc.connect(url)
    fresh_tow(proxy)
    for _ in range(41):  # past the still part
        first = proxy.tank.step(0.5, -0.5)
    assert first["live"]
    bad_calls = [
        (math.nan, 0.0),
        (0.0, math.inf),
        (1.5, 0.0),
        (0.0, -1.0001),
        ("0.1", 0.2),
        (True, 0.0),
        ([0.1], 0.2),
        ({"a": 1.0}, 0.0),
        (0.1,),
        (0.1, 0.2, 0.3),
        (),
    ]
    for args in bad_calls:
        err = fault_of(proxy.tank.step, *args)
        assert err.faultCode == protocol.BAD_ARGUMENT, (args, err)
        assert "last valid command (0.5, -0.5)" in err.faultString
    nxt = proxy.tank.step(1, -1)  # XML-RPC ints are numbers
    assert nxt["t"] == pytest.approx(first["t"] + 0.1)  # refusals took no time
    assert nxt["live"] and not nxt["done"]


def test_stop_from_another_connection(lockstep_server):
    url, log = lockstep_server
    agent, lab = rpc.connect(url), rpc.connect(url)
    fresh_tow(agent)
    for _ in range(45):
        agent.tank.step(0.2, 0.2)
    assert lab.tank.stop() is True
    err = fault_of(agent.tank.step, 0.2, 0.2)
    assert err.faultCode == protocol.ABORTED and "tank.stop" in err.faultString
    assert agent.tank.end_episode()["samples"] == 4500
    stops = [e for e in read_log(log) if e["event"] == "stop"]
    assert stops[-1]["state"] == "towing" and stops[-1]["motors"] == [0.0, 0.0]
    assert lab.tank.stop() is True  # from any state



def test_an_aborted_tow_is_not_ended_by_a_start(lockstep_server):
    url, _ = lockstep_server
    agent, lab = rpc.connect(url), rpc.connect(url)
    episode = fresh_tow(agent)
    agent.tank.step(0.1, 0.1)
    assert lab.tank.stop() is True
    # A start (from anyone) is refused, naming the aborted tow, and ends nothing:
    # the owner still learns of the abort at its next step, as the fault text says.
    err = fault_of(lab.tank.start_episode)
    assert err.faultCode == protocol.WRONG_STATE
    assert f"aborted (episode {episode}" in err.faultString, err.faultString
    err = fault_of(agent.tank.step, 0.1, 0.1)
    assert err.faultCode == protocol.ABORTED and "tank.end_episode" in err.faultString
    assert agent.tank.end_episode()["episode"] == episode
    assert agent.tank.start_episode()["episode"] == episode + 1

BOMB = """<?xml version="1.0"?>
<!DOCTYPE lolz [
 <!ENTITY lol "lol">
 <!ENTITY lol1 "&lol;&lol;&lol;&lol;&lol;&lol;&lol;&lol;&lol;&lol;">
 <!ENTITY lol2 "&lol1;&lol1;&lol1;&lol1;&lol1;&lol1;&lol1;&lol1;&lol1;&lol1;">
 <!ENTITY lol3 "&lol2;&lol2;&lol2;&lol2;&lol2;&lol2;&lol2;&lol2;&lol2;&lol2;">
 <!ENTITY lol4 "&lol3;&lol3;&lol3;&lol3;&lol3;&lol3;&lol3;&lol3;&lol3;&lol3;">
 <!ENTITY lol5 "&lol4;&lol4;&lol4;&lol4;&lol4;&lol4;&lol4;&lol4;&lol4;&lol4;">
 <!ENTITY lol6 "&lol5;&lol5;&lol5;&lol5;&lol5;&lol5;&lol5;&lol5;&lol5;&lol5;">
 <!ENTITY lol7 "&lol6;&lol6;&lol6;&lol6;&lol6;&lol6;&lol6;&lol6;&lol6;&lol6;">
 <!ENTITY lol8 "&lol7;&lol7;&lol7;&lol7;&lol7;&lol7;&lol7;&lol7;&lol7;&lol7;">
 <!ENTITY lol9 "&lol8;&lol8;&lol8;&lol8;&lol8;&lol8;&lol8;&lol8;&lol8;&lol8;">
]>
<methodCall><methodName>tank.step</methodName><params>
<param><value><string>&lol9;</string></value></param>
<param><value><double>0</double></value></param></params></methodCall>"""


def _post(url: str, body: bytes, headers: dict | None = None):
    host, port = url.split("//")[1].strip("/").split(":")
    conn = http.client.HTTPConnection(host, int(port), timeout=10)
    try:
        conn.request(
            "POST",
            "/",
            body=body,
            headers={"Content-Type": "text/xml", **(headers or {})},
        )
        resp = conn.getresponse()
        return resp.status, resp.read()
    finally:
        conn.close()


@pytest.mark.parametrize(
    "body",
    [BOMB.encode(), b"\x00\xffnot xml at all<<", b"<methodCall>", b""],
    ids=["entity-bomb", "garbage", "truncated", "empty"],
)
def test_hostile_bodies_get_a_fault_and_the_server_lives(lockstep_server, body):
    url, _ = lockstep_server
    status, reply = _post(url, body)
    assert status == 200 and b"<fault>" in reply
    assert rpc.connect(url).tank.info()["protocol"] == "T1"


def test_oversized_body_is_refused(lockstep_server):
    url, _ = lockstep_server
    status, _ = _post(url, b"x", {"Content-Length": str(rpc.MAX_REQUEST_BYTES + 1)})
    assert status == 413
    assert rpc.connect(url).tank.info()["protocol"] == "T1"


# -- the emulator server, paced ------------------------------------------------------


def test_paced_tow_keeps_tank_time(paced_server):
    url, _ = paced_server
    proxy = rpc.connect(url)
    fresh_tow(proxy)
    t0 = time.monotonic()
    outs = []
    while not (outs and outs[-1]["done"]):
        outs.append(proxy.tank.step(-0.5, 0.5))
    wall = time.monotonic() - t0
    assert 0.9 * 2.0 / 5 <= wall < 2.0  # 2 tank seconds at speedup 5: 0.4 s
    ts_ = [o["t"] for o in outs]
    assert ts_[-1] == pytest.approx(2.0) and np.all(np.diff(ts_) > 0)
    assert len(outs) >= 17  # 20 intervals; a slow answer may skip one
    assert all(o["live"] == (o["t"] > 0.5 + 1e-9) for o in outs)
    assert proxy.tank.end_episode()["samples"] == 2000


def test_watchdog_zeroes_the_motors_after_three_silent_intervals(paced_server):
    url, log = paced_server
    proxy = rpc.connect(url)
    episode = fresh_tow(proxy)
    out = proxy.tank.step(0.0, 0.0)
    while not out["live"]:
        out = proxy.tank.step(0.7, -0.7)
    for _ in range(2):
        out = proxy.tank.step(0.7, -0.7)
    last = time.time()
    time.sleep(0.25)  # > 3 intervals of 20 ms
    err = fault_of(proxy.tank.step, 0.7, -0.7)
    assert err.faultCode == protocol.ABORTED and "watchdog" in err.faultString
    limit = 3 * 0.1 / 5
    dog = [
        e for e in read_log(log) if e["event"] == "watchdog" and e["episode"] == episode
    ]
    assert len(dog) == 1 and dog[0]["motors"] == [0.0, 0.0]
    tolerance = 0.03  # scheduling on a shared machine
    assert limit <= dog[0]["silence_s"] <= limit + tolerance
    assert dog[0]["wall"] - last <= limit + tolerance
    # Still aborted until the tow ends; then a new one starts.
    err = fault_of(proxy.tank.step, 0.0, 0.0)
    assert err.faultCode == protocol.ABORTED
    proxy.tank.end_episode()
    assert proxy.tank.start_episode()["episode"] == episode + 1
    proxy.tank.stop()


def test_stop_interrupts_a_waiting_step():
    emu = te.TankEmulator(tp.TankFacts(still_s=0.0, tow_s=100.0), speedup=0.5)
    try:
        emu.tank_start_episode()
        faults = []

        def agent():
            try:
                emu.tank_step(0.1, 0.1)  # waits for a 0.2 s wall interval
            except xmlrpc.client.Fault as err:
                faults.append(err)

        thread = threading.Thread(target=agent)
        thread.start()
        time.sleep(0.05)
        t0 = time.monotonic()
        assert emu.tank_stop() is True
        thread.join(timeout=2)
        assert time.monotonic() - t0 < 0.1
        assert faults and faults[0].faultCode == protocol.ABORTED
        assert emu.motors == (0.0, 0.0)
    finally:
        emu.close()


# -- one client per tow (the lease) -------------------------------------------------

#: The two clocks of the emulator; paced at speedup 1: 100 ms intervals, a 300 ms
#: watchdog, slack enough for a shared machine.
MODES = {"lockstep": dict(lockstep=True, watchdog_s=30.0), "paced": dict(speedup=1.0)}


@contextlib.contextmanager
def served(tmp_path, mode="lockstep", emulator_options=(), wrap=None, **facts):
    """An in-process emulator served on loopback, logging to ``events.jsonl``; yields
    ``(emulator, url, log)``. By default live from the first interval, a tow far
    longer than any test, the carriage back at once. ``wrap(emulator)`` runs before
    it is served (to replace a wire method)."""
    log = tmp_path / "events.jsonl"
    facts = tp.TankFacts(**{"tow_s": 60.0, "still_s": 0.0, "reset_s": 0.0, **facts})
    options = {**MODES[mode], **dict(emulator_options)}
    emu = te.TankEmulator(facts, noise_std=0.0, log=str(log), **options)
    if wrap is not None:
        wrap(emu)
    serving = te.serve(emu)
    try:
        yield emu, serving.url, log
    finally:
        serving.close()


def ends_of(log) -> dict:
    """``{episode: its end_episode event}``."""
    return {e["episode"]: e for e in read_log(log) if e["event"] == "end_episode"}


@pytest.mark.parametrize("mode", MODES)
def test_a_second_client_with_another_lease_is_refused_while_the_owner_tows(
    mode, tmp_path
):
    with served(tmp_path, mode) as (emu, url, log):
        owner, rival = rpc.connect(url), rpc.connect(url)
        old = rival.tank.start_episode()  # the rival's earlier tow: its lease is stale
        rival.tank.end_episode(old["lease"])
        mine = owner.tank.start_episode()
        episode, lease = mine["episode"], mine["lease"]
        assert episode == 2 and lease != old["lease"]
        first = owner.tank.step(0.5, -0.5, lease)
        for other in (old["lease"], secrets.token_hex(16)):
            for call, args in (
                (rival.tank.step, (-1.0, 1.0, other)),
                (rival.tank.end_episode, (other,)),
            ):
                err = fault_of(call, *args)
                assert err.faultCode == protocol.WRONG_STATE, err
                assert f"tow {episode} belongs to another client" in err.faultString
                assert f"towing (episode {episode}" in err.faultString
        err = fault_of(rival.tank.start_episode)
        assert err.faultCode == protocol.WRONG_STATE
        assert f"towing (episode {episode}" in err.faultString
        # The owner's tow went on untouched: its command, its clock.
        assert emu.motors == (0.5, -0.5) and emu.state == "towing"
        nxt = owner.tank.step(0.5, -0.5, lease)
        assert nxt["live"] and not nxt["done"]
        if mode == "lockstep":
            assert nxt["t"] == pytest.approx(first["t"] + 0.1)  # refusals took none
        else:
            assert nxt["t"] > first["t"]
        assert owner.tank.end_episode(lease)["episode"] == episode
    events = read_log(log)
    refused = [e for e in events if e["event"] == "fault" and e["episode"] == episode]
    assert [e["code"] for e in refused] == [protocol.WRONG_STATE] * 5
    end = ends_of(log)[episode]
    assert end["leased"] and (end["steps_leased"], end["steps_bare"]) == (2, 0)
    # The log says whether a call carried the lease, never the lease itself.
    assert lease not in log.read_text() and old["lease"] not in log.read_text()


@pytest.mark.parametrize("mode", MODES)
def test_a_client_without_a_lease_is_served_as_before(mode, tmp_path):
    with served(tmp_path, mode, tow_s=0.5, still_s=0.2) as (emu, url, log):
        proxy = rpc.connect(url)
        episode = proxy.tank.start_episode()["episode"]  # the lease left unread
        outs = []
        while not (outs and outs[-1]["done"]):
            outs.append(proxy.tank.step(-1.0, 1.0))  # the table's two arguments
            assert len(outs) <= 5
        assert outs[-1]["t"] == pytest.approx(0.5)
        assert all(o["live"] == (o["t"] > 0.2 + 1e-9) for o in outs)
        if mode == "lockstep":
            assert [o["live"] for o in outs] == [False, False, True, True, True]
        assert proxy.tank.end_episode() == {"episode": episode, "samples": 500}
        assert emu.motors == (0.0, 0.0)
    end = ends_of(log)[episode]
    assert not end["leased"]
    assert (end["steps_leased"], end["steps_bare"]) == (0, len(outs))


def test_a_call_without_a_lease_is_served_in_a_leased_tow(tmp_path):
    # Protocol T: a call with no lease is served as before, so a client written
    # to the table (a lab's console, the paper's program) still reaches a tow that a
    # lease-aware client started.
    with served(tmp_path) as (emu, url, log):
        owner, legacy = rpc.connect(url), rpc.connect(url)
        mine = owner.tank.start_episode()
        owner.tank.step(0.5, 0.5, mine["lease"])
        assert legacy.tank.step(0.25, -0.25)["t"] == pytest.approx(0.2)
        assert emu.motors == (0.25, -0.25)
        assert legacy.tank.end_episode()["episode"] == mine["episode"]
    end = ends_of(log)[mine["episode"]]
    assert not end["leased"] and (end["steps_leased"], end["steps_bare"]) == (1, 1)


def test_a_malformed_lease_is_a_bad_argument(live_emulator):
    emu = live_emulator  # its tow's lease was not kept
    for bad in ("", "abc", "G" * 32, "0" * 33, "\u00e9" * 32):
        for call, args in (
            (emu.tank_step, (0.1, 0.2, bad)),
            (emu.tank_end_episode, (bad,)),
        ):
            err = fault_of(call, *args)
            assert err.faultCode == protocol.BAD_ARGUMENT, (bad, err)
            assert "32 hex digits" in err.faultString
            assert len(bad) < 3 or bad not in err.faultString  # never echoed
    for args in ((1,), ("a" * 32, "b" * 32), (0.5, 0.5)):
        err = fault_of(emu.tank_end_episode, *args)
        assert err.faultCode == protocol.BAD_ARGUMENT, (args, err)
        assert "takes no arguments, or the lease" in err.faultString
    assert emu.state == "towing" and emu.motors == (0.0, 0.0)


def test_the_emergency_stop_is_open_to_anyone_during_a_leased_tow(tmp_path):
    with served(tmp_path) as (emu, url, _):
        owner, lab = rpc.connect(url), rpc.connect(url)
        mine = owner.tank.start_episode()
        owner.tank.step(0.7, 0.7, mine["lease"])
        assert lab.tank.stop() is True  # no lease: the stop button is everyone's
        assert emu.motors == (0.0, 0.0) and emu.state == "aborted"
        err = fault_of(owner.tank.step, 0.7, 0.7, mine["lease"])
        assert err.faultCode == protocol.ABORTED and "tank.stop" in err.faultString
        # The aborted tow is still the owner's to end.
        err = fault_of(lab.tank.end_episode, secrets.token_hex(16))
        assert err.faultCode == protocol.WRONG_STATE
        assert f"tow {mine['episode']} belongs to another client" in err.faultString
        assert owner.tank.end_episode(mine["lease"])["episode"] == mine["episode"]
        assert lab.tank.stop() is True  # from any state


def test_a_rivals_refused_calls_do_not_feed_the_watchdog(tmp_path):
    fast = {"speedup": 5.0}  # 20 ms intervals, a 60 ms watchdog
    with served(tmp_path, "paced", emulator_options=fast) as (_, url, log):
        owner, rival = rpc.connect(url), rpc.connect(url)
        mine = owner.tank.start_episode()
        owner.tank.step(0.3, 0.3, mine["lease"])
        stale = secrets.token_hex(16)
        calls, until = 0, time.monotonic() + 0.3  # 15 intervals of a rival only
        while time.monotonic() < until:
            assert fault_of(rival.tank.step, 0.3, 0.3, stale).faultCode == (
                protocol.WRONG_STATE
            )
            calls += 1
        err = fault_of(owner.tank.step, 0.3, 0.3, mine["lease"])
        assert err.faultCode == protocol.ABORTED and "watchdog" in err.faultString
    assert calls >= 3
    assert any(e["event"] == "watchdog" for e in read_log(log))


def test_the_emulators_replies_pass_the_clients_checks():
    # The payload checks are written once (jaxflow.tank.protocol): what the tank
    # sends is what the agent's environment accepts, unchanged.
    emu = te.TankEmulator(
        tp.TankFacts(tow_s=0.5, still_s=0.2, reset_s=0.0), lockstep=True
    )
    try:
        assert protocol.check_info(emu.tank_info()) == emu.tank_info()
        started = emu.tank_start_episode()
        episode, lease = protocol.check_start_reply(started)
        assert (episode, LEASE_FORM.fullmatch(lease) is not None) == (1, True)
        outs = [emu.tank_step(0.5, -0.5, lease) for _ in range(6)]  # one past done
        assert all(protocol.check_step_reply(o) == o for o in outs)
        assert outs[-1] == {**outs[-2], "live": False}
    finally:
        emu.close()


# -- one client per tow: the project's environment ----------------------------------


def _drive_env(url, on_step=None, still_tow=True):
    """One tow of ``jaxflow.tank.env.TankEnv`` through its jitted ``reset`` and
    ``step`` (the trainer's path), then a still tow (its host-side ``still_tow``);
    returns the environment and each step's ``info``."""
    import jax
    import jax.numpy as jnp

    env = make_tank_env(url, spare_s=0.0, on_step=on_step)
    key = jax.random.PRNGKey(0)
    _, state = jax.jit(env.reset)(key)
    step = jax.jit(env.step)
    infos = []
    for _ in range(env.n_actions):
        _, state, _, _, _, info = step(key, state, jnp.array([0.4, -0.4]))
        infos.append(info)
    if still_tow:
        env.still_tow(0.6)
    return env, infos


@pytest.mark.parametrize("tank_leases", [True, False], ids=["leased", "lease-less"])
def test_the_project_env_sends_the_lease(tank_leases, tmp_path):
    leases = []

    def wrap(emu):
        start = emu.tank_start_episode

        def start_episode(*args):  # the tank's reply, with or without its lease
            out = start(*args)
            leases.append(out["lease"])
            return out if tank_leases else {"episode": out["episode"]}

        emu.tank_start_episode = start_episode

    with served(tmp_path, wrap=wrap, tow_s=1.0, still_s=0.5) as (emu, url, log):
        rival = rpc.connect(url)
        rival.tank.start_episode()  # tow 1: the rival's; the tank's lease kept
        stale = leases[-1]
        rival.tank.end_episode(stale)
        refused = []

        def intrude(k, cd, cl):  # mid-tow, the rival tries its stale lease
            try:
                rival.tank.step(-1.0, 1.0, stale)
            except xmlrpc.client.Fault as err:
                refused.append(err)

        env, infos = _drive_env(url, on_step=intrude)
    assert [int(i["status"]) for i in infos] == [0] * 5
    assert not any(bool(i["failed"]) for i in infos)
    # Refused while the env's tow 2 ran (the last try came after its end).
    assert len(refused) == 5
    assert all(f.faultCode == protocol.WRONG_STATE for f in refused)
    assert all("tow 2 belongs to another client" in f.faultString for f in refused[:4])
    # On the tank's side: every call of tows 2 (reset and steps) and 3 (still_tow)
    # carried the lease where the tank gave one, none where it did not.
    ends = ends_of(log)
    for episode in (2, 3):
        end = ends[episode]
        counts = (end["steps_leased"], end["steps_bare"])
        assert end["leased"] is tank_leases
        assert counts == ((10, 0) if tank_leases else (0, 10)), end
    # No lease in the env's records or the tank's log.
    text = log.read_text() + json.dumps(env.tows)
    assert len(leases) == 3 and not any(lease in text for lease in leases)


def test_the_env_checks_the_step_reply_with_the_protocol(tmp_path):
    calls = []

    def wrap(emu):
        step = emu.tank_step

        def tank_step(*args):  # the 8th call (live step 3) answers live as an int
            calls.append(args)
            out = step(*args)
            return {**out, "live": 1} if len(calls) == 8 else out

        emu.tank_step = tank_step

    with served(tmp_path, wrap=wrap, tow_s=1.0, still_s=0.5) as (_, url, log):
        env, infos = _drive_env(url, still_tow=False)
    statuses = [int(info["status"]) for info in infos]
    assert statuses[:3] == [0, 0, REFUSED]  # then the rest answers without the tank
    assert all(bool(info["failed"]) for info in infos[2:])
    assert "live must be a boolean, got 1" in env.tows[-1]["status"]
    assert len(calls) == 8  # nothing sent after the bad reply
    assert ends_of(log)[1]["leased"]  # the tow was ended, by its owner
