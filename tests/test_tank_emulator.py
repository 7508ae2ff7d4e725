"""The tank surrogate, the protocol T emulator and the protocol A lab client.

Known answers of the surrogate (Fan et al. 2020: Cd0 1.171, Cd* 0.72, 1.7, the power
optimum near eps2/eps_max 0.8), its measured lag, shedding frequency and noise, the
volts conversion, fuzzed input checks, and real emulator servers in subprocesses
driven through ``jaxflow.tank.rpc`` as the agent's environment will drive them
(``shared/TANK_PROTOCOL.md``).
"""

from __future__ import annotations

import contextlib
import http.client
import json
import math
import pathlib
import subprocess
import sys
import threading
import time
import xmlrpc.client

import numpy as np
import pytest
import servers
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import jaxflow.tank.__main__ as tcli
from jaxflow.tank import calibration as tcal
from jaxflow.tank import cfd as tc
from jaxflow.tank import emulator as te
from jaxflow.tank import lab as tl
from jaxflow.tank import protocol, rpc
from jaxflow.tank import protocol as tp
from jaxflow.tank import surrogate as ts

ROOT = pathlib.Path(__file__).resolve().parents[1]
FUZZ = settings(
    max_examples=60,
    deadline=None,
    suppress_health_check=[HealthCheck.function_scoped_fixture],
)
INFO_NUMBERS = protocol.TANK_INFO_FIELDS[1:]


# -- helpers: emulator subprocesses --------------------------------------------------


def _command(*args: str) -> list[str]:
    return [sys.executable, "-m", "jaxflow.tank", *args]


def _env(**extra) -> dict:
    return servers.clean_env(**extra)


@contextlib.contextmanager
def emulator(*args: str, env: dict | None = None, startup_s: float = 30.0):
    """A tank emulator subprocess on a free port; yields its URL; always killed."""
    with servers.emulator(*args, env=env or _env()) as served:
        served.ready(startup_s)
        yield served.url


def read_log(path: pathlib.Path) -> list[dict]:
    return [json.loads(line) for line in path.read_text().splitlines() if line]


def fresh_tow(proxy) -> int:
    """End whatever tow a shared server is in, then start one."""
    with contextlib.suppress(xmlrpc.client.Fault):
        proxy.tank.end_episode()
    return proxy.tank.start_episode()["episode"]


def fault_of(call, *args) -> xmlrpc.client.Fault:
    with pytest.raises(xmlrpc.client.Fault) as info:
        call(*args)
    return info.value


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


# -- the static map ------------------------------------------------------------------


def test_static_map_known_answers():
    cd0, cl0 = ts.static_coefficients(0.0, 0.0)
    assert cd0 == pytest.approx(1.171, abs=1e-12) and cl0 == 0.0
    cd_star, cl_star = ts.static_coefficients(-1.0, 1.0)
    assert cd_star == pytest.approx(0.72, abs=1e-12) and cl_star == 0.0
    grid = np.linspace(-1.0, 1.0, 201)
    x1, x2 = np.meshgrid(grid, grid, indexing="ij")
    cd, cl = ts.static_coefficients(x1, x2)
    assert cd.min() == pytest.approx(0.72, abs=1e-12)
    assert cd.max() == pytest.approx(1.70, abs=1e-12)
    i, j = np.unravel_index(np.argmin(cd), cd.shape)
    assert (grid[i], grid[j]) == (-1.0, 1.0)
    i, j = np.unravel_index(np.argmax(cd), cd.shape)
    assert (grid[i], grid[j]) == (1.0, -1.0)
    # Cl = 0 on the anti-diagonal (the dashed contour of Fan et al. Fig. 3b).
    _, cl_anti = ts.static_coefficients(-grid, grid)
    np.testing.assert_array_equal(cl_anti, 0.0)


def test_static_power_optimum_near_0_8():
    s, eta = ts.best_static_eta()
    assert 0.75 <= s <= 0.85
    grid = np.linspace(-1.0, 1.0, 2001)
    etas = ts.static_eta(grid)
    assert grid[np.argmax(etas)] == pytest.approx(s, abs=1e-3)
    assert etas.max() == pytest.approx(eta, abs=1e-6)
    # The closed form of the docstring (0.3735 is rounded), and the optimum at 0.8.
    pos = grid[grid >= 0]
    g = 0.5 * pos - 0.40663 * pos**2 + 0.90663 * pos**3
    np.testing.assert_allclose(
        ts.static_eta(pos), 0.451 * g - 0.3735 * pos**3, atol=2e-4
    )
    assert s == pytest.approx(0.8, abs=1e-6)


def test_static_drag_falls_at_first_order_from_rest():
    # Along eps2 = -eps1 the slope at rest is -0.451 * 0.5 / 2 per unit of x2 (the
    # measured trend of Fan et al. Fig. 2c falls from rest), the same from both sides.
    h = 1e-6
    up, _ = ts.static_coefficients(-h, h)
    down, _ = ts.static_coefficients(h, -h)
    assert (up - 1.171) / h == pytest.approx(-0.2255, rel=1e-4)
    assert (down - 1.171) / -h == pytest.approx(-0.2255, rel=1e-4)


@pytest.mark.parametrize("bad", [math.nan, math.inf, 1.5, -1.01])
def test_static_map_refuses_outside_the_box(bad):
    with pytest.raises(ValueError, match="x2"):
        ts.static_coefficients(0.0, bad)


# -- the surrogate's dynamics --------------------------------------------------------


def quiet(lag_s=1.0, **kw):
    return ts.TankSurrogate(
        tp.TankFacts(),
        0,
        noise_std=0.0,
        lag_s=lag_s,
        shedding_cl=0.0,
        shedding_cd=0.0,
        **kw,
    )


@pytest.mark.parametrize("lag_s", [1.0, 0.5])
def test_lag_time_constant_from_a_step_response(lag_s):
    tank = quiet(lag_s)
    for _ in range(5):
        tank.advance(0.0, 0.0)
    clean = np.concatenate([tank.advance(-1.0, 1.0)["clean"] for _ in range(20)])
    t = (np.arange(len(clean)) + 1) / 1000.0
    # Cd - Cd* = (Cd0 - Cd*) exp(-t / tau): fit the slope of its logarithm.
    excess = clean[:, 0] - 0.72
    keep = excess > 1e-6
    slope = np.polyfit(t[keep], np.log(excess[keep]), 1)[0]
    assert -1.0 / slope == pytest.approx(lag_s, rel=0.02)
    assert excess[0] == pytest.approx(0.451, rel=0.01)


def test_shedding_frequency_from_a_long_noiseless_trace():
    tank = ts.TankSurrogate(tp.TankFacts(), 3, noise_std=0.0)
    cl = np.concatenate([tank.advance(0.0, 0.0)["clean"][:, 1] for _ in range(600)])
    cl = cl - cl.mean()
    n = 8 * len(cl)  # zero-padded for a finer frequency grid
    freq = np.fft.rfftfreq(n, 1e-3)
    peak = freq[np.argmax(np.abs(np.fft.rfft(cl, n)))]
    assert peak == pytest.approx(0.2 * 0.2 / 0.0508, rel=0.05)
    assert abs(peak - 0.787) / 0.787 < 0.05
    assert np.std(cl) == pytest.approx(0.3 / math.sqrt(2), rel=0.02)


def test_control_suppresses_shedding():
    tank = ts.TankSurrogate(tp.TankFacts(), 1, noise_std=0.0)
    rest = np.concatenate([tank.advance(0.0, 0.0)["clean"][:, 1] for _ in range(100)])
    for _ in range(100):  # ten lag times to settle
        tank.advance(-1.0, 1.0)
    ctrl = np.concatenate([tank.advance(-1.0, 1.0)["clean"][:, 1] for _ in range(100)])
    assert np.std(ctrl) == pytest.approx(0.2 * np.std(rest), rel=0.05)


def test_noise_std_of_interval_averages():
    for std in (ts.DEFAULT_NOISE_STD, math.sqrt(11.0)):
        tank = ts.TankSurrogate(tp.TankFacts(), 7, noise_std=std)
        outs = [tank.advance(0.3, -0.2) for _ in range(1500)]
        err = np.array(
            [(o["cd"] - o["cd_clean"], o["cl"] - o["cl_clean"]) for o in outs]
        )
        np.testing.assert_allclose(err.std(axis=0), std, rtol=0.10)
        assert tank.sample_std == pytest.approx(std * 10.0)
    assert outs[0]["samples"].shape == (100, 2)
    assert tank.samples_recorded == 1500 * 100


def test_surrogate_is_deterministic_given_the_seed():
    def run(seed):
        tank = ts.TankSurrogate(tp.TankFacts(), seed)
        tows = []
        for _ in range(2):
            tank.reset()
            tows.append([tank.advance(0.5, -0.5)["samples"] for _ in range(3)])
        return np.array(tows)

    np.testing.assert_array_equal(run(4), run(4))
    assert not np.array_equal(run(4), run(5))


@pytest.mark.parametrize(
    "change, field",
    [
        (dict(control_hz=0.0), "control_hz"),
        (dict(daq_hz=math.nan), "daq_hz"),
        (dict(U=-0.2), "U"),
        (dict(tow_s=math.inf), "tow_s"),
        (dict(still_s=40.0), "still_s"),
        (dict(still_s=-1.0), "still_s"),
        (dict(reset_s=math.nan), "reset_s"),
        (dict(daq_hz=1005.0), "daq_hz"),
        (dict(d=0.1), "d"),
        (dict(rho=True), "rho"),
    ],
)
def test_tank_facts_refuse_bad_values(change, field):
    with pytest.raises(ValueError, match=field):
        tp.TankFacts(**change)


def test_tank_facts_counts():
    f = tp.TankFacts()
    assert (f.n_daq, f.n_still, f.n_intervals, f.n_live) == (100, 40, 400, 360)
    assert f.shedding_hz == pytest.approx(0.787, abs=1e-3)
    assert f.L == pytest.approx(9 * f.D) and f.d == pytest.approx(f.D / 8)


# -- volts ---------------------------------------------------------------------------


@FUZZ
@given(
    samples=st.lists(
        st.tuples(st.floats(-50, 50), st.floats(-50, 50)), min_size=1, max_size=120
    ),
    offset=st.lists(st.floats(-2, 2), min_size=6, max_size=6),
    cross=st.floats(0.0, 0.1),
)
def test_volts_round_trip(samples, offset, cross):
    facts = tp.TankFacts()
    cal = tcal.example_calibration() @ (np.eye(6) + cross * np.ones((6, 6)) / 6)
    s = np.asarray(samples)
    volts = tcal.coefficients_to_volts(s, cal, facts, offset)
    assert len(volts) == 6 * len(s) and all(type(v) is float for v in volts)
    rest = tcal.coefficients_to_volts(np.zeros((7, 2)), cal, facts, offset)
    want = s.mean(axis=0)[::-1]  # (cl, cd)
    got = tcal.volts_to_coefficients(volts, cal, facts, tare=rest)
    np.testing.assert_allclose(got, want, atol=1e-9, rtol=0)
    tare = tcal.volts_to_coefficients(rest, cal, facts)
    got2 = tcal.volts_to_coefficients(volts, cal, facts, tare=tare)
    np.testing.assert_allclose(got2, want, atol=1e-9, rtol=0)


def test_volts_conversion_by_hand():
    facts = tp.TankFacts()
    cal = np.eye(6)
    # One lbf of lift on channel 0, two of drag on channel 1, for two samples each.
    volts = [1.0, 1.0, 2.0, 2.0] + [0.0] * 8
    cl, cd = tcal.volts_to_coefficients(volts, cal, facts)
    q = 0.5 * 1000 * 0.2**2 * 0.0508 * 9 * 0.0508
    assert cl == pytest.approx(4.44822 / q) and cd == pytest.approx(2 * 4.44822 / q)


def _finite(x) -> bool:
    try:
        return math.isfinite(x)
    except OverflowError:  # a huge int is finite, if too large for a float
        return True


def _valid_volts(v) -> bool:
    return (
        isinstance(v, list)
        and 0 < len(v)
        and len(v) % 6 == 0
        and all(
            isinstance(x, int | float) and not isinstance(x, bool) and _finite(x)
            for x in v
        )
    )


JUNK = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True),
    st.integers(-(10**400), 10**400),
    st.booleans(),
    st.text(max_size=4),
    st.none(),
    st.lists(st.floats(-1, 1), max_size=2),
    st.dictionaries(st.text(max_size=2), st.integers(), max_size=2),
)
VOLTS = st.one_of(
    st.lists(st.floats(-10, 10), min_size=0, max_size=30),
    st.lists(JUNK, min_size=0, max_size=18),
    st.lists(st.floats(-10, 10), min_size=6, max_size=6).map(lambda v: v + [math.nan]),
    st.text(max_size=10),
    st.none(),
    st.integers(),
    st.dictionaries(st.text(max_size=2), st.floats(), max_size=3),
)


@FUZZ
@given(volts=VOLTS, tare=st.one_of(st.none(), VOLTS))
def test_volts_to_coefficients_refuses_every_malformed_input(volts, tare):
    facts, cal = tp.TankFacts(), tcal.example_calibration()
    valid = _valid_volts(volts) and (tare is None or _valid_volts(tare))
    try:
        out = tcal.volts_to_coefficients(volts, cal, facts, tare=tare)
    except ValueError as err:
        # Refused: fine if malformed, or if absurd values overflowed.
        assert not valid or "too large" in str(err), err
        return
    assert valid, f"accepted malformed input {volts!r:.200} (tare {tare!r:.100})"
    assert out.shape == (2,) and np.all(np.isfinite(out))


@pytest.mark.parametrize(
    "cal, tare, match",
    [
        (np.eye(5), None, "6x6"),
        (np.full((6, 6), np.nan), None, "non-finite"),
        ("x", None, "6x6"),
        (np.eye(6), np.array([np.nan, 0.0]), "tare"),
        (np.eye(6), [0.0, 0.0], "tare"),
    ],
)
def test_volts_to_coefficients_refuses_bad_calibration_or_tare(cal, tare, match):
    with pytest.raises(ValueError, match=match):
        tcal.volts_to_coefficients([0.0] * 6, cal, tp.TankFacts(), tare=tare)


def test_load_calibration_formats(tmp_path):
    cal = tcal.example_calibration()
    spaced = tmp_path / "spaced.txt"
    np.savetxt(spaced, cal, header="ATI Gamma, serial 0000 (made up)")
    np.testing.assert_allclose(tcal.load_calibration(spaced), cal, rtol=1e-15)
    commas = tmp_path / "commas.csv"
    rows = "\n".join(
        ", ".join(repr(float(x)) for x in row) + "  # row, with a comma" for row in cal
    )
    commas.write_text("# volts -> lbf, lbf-in\n" + rows + "\n")
    np.testing.assert_array_equal(tcal.load_calibration(commas), cal)


@pytest.mark.parametrize(
    "text, match",
    [
        ("1 2 3\n", "6x6"),
        ("\n".join(" ".join(["1"] * 6) for _ in range(6)), "singular"),
        ("\n".join(" ".join(["nan"] * 6) for _ in range(6)), "non-finite"),
        ("hello world\n", "table of numbers"),
        ("", "6x6"),
    ],
)
def test_load_calibration_refuses_with_the_file_name(tmp_path, text, match):
    path = tmp_path / "cal.txt"
    path.write_text(text)
    with pytest.raises(ValueError, match=match) as info:
        tcal.load_calibration(path)
    assert "cal.txt" in str(info.value)


def test_load_calibration_missing_file(tmp_path):
    with pytest.raises(ValueError, match="nope.txt"):
        tcal.load_calibration(tmp_path / "nope.txt")


CELL = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True).map(repr),
    st.integers(-5, 5).map(str),
    st.sampled_from(["", "x", "1e999", "0x10", "--1", ",", "#", "1,,2", "\t"]),
)


@FUZZ
@given(
    rows=st.lists(st.lists(CELL, min_size=0, max_size=8), min_size=0, max_size=8),
    sep=st.sampled_from([" ", ",", ", ", "\t"]),
    raw=st.one_of(st.none(), st.binary(max_size=40)),
)
def test_load_calibration_fuzzed(tmp_path, rows, sep, raw):
    path = tmp_path / "fuzz.cal"
    if raw is not None:
        path.write_bytes(raw)
    else:
        path.write_text("\n".join(sep.join(r) for r in rows))
    try:
        cal = tcal.load_calibration(path)
    except ValueError as err:
        assert "fuzz.cal" in str(err)
        return
    assert cal.shape == (6, 6) and np.all(np.isfinite(cal))
    assert np.linalg.cond(cal) < 1e10


def test_example_calibration_is_well_conditioned():
    cal = tcal.example_calibration()
    assert cal.shape == (6, 6) and np.linalg.cond(cal) < 20
    np.testing.assert_array_equal(cal, tcal.example_calibration())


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
    t_before = emu._k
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
        assert emu._k == t_before  # a refused call does not advance time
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
        assert proxy.tank.start_episode() == {"episode": 1}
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
        assert emu.tank_start_episode() == {"episode": 2}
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


# -- command line and security -------------------------------------------------------


@pytest.mark.parametrize(
    "args, words",
    [
        (["--host", "0.0.0.0", "--port", "0"], "token"),
        (["--speedup", "0"], "speedup"),
        (["--speedup", "nan"], "speedup"),
        (["--still-s", "50"], "still_s"),
        (["--backend", "lattice"], "backend"),
        (["--drive-agent", "http://127.0.0.1:1/"], "episodes"),
        (["--drive-agent", "ftp://x/", "--episodes", "1"], "http"),
        # the convention's names: the old ones are gone
        (["--noise-std", "0.1"], "unrecognized arguments: --noise-std"),
        (["--cfd-cells-per-d", "24"], "unrecognized arguments"),
        (["--drive-agent", "http://127.0.0.1:1/", "--episodes", "1",
          "--resume-from", "2"], "unrecognized arguments: --resume-from"),
        (["--backend", "cfd", "--cells-per-d", "4"], "--cells-per-d 4"),
        (["--preset", "lattice"], "invalid choice"),
        (["--sensor-noise", "-1"], "--sensor-noise must be"),
        # drive-mode options without --drive-agent
        (["--episodes", "3"], "--episodes: options of the drive mode"),
        (["--json", "x.json"], "--json: options of the drive mode"),
        (["--drive-agent", "http://127.0.0.1:1/", "--episodes", "1",
          "--eval-every", "0"], "--eval-every must be >= 1"),
        (["--drive-agent", "http://127.0.0.1:1/", "--episodes", "1",
          "--restore", "-2"], "--restore must be"),
        # output files, before anything starts
        (["--log", "/no/such/folder/events.jsonl"], "does not exist"),
        (["--log", "/"], "is a directory"),
        (["--log", ""], "--log: an empty path"),
        (["--drive-agent", "http://127.0.0.1:1/", "--episodes", "1",
          "--json", "/"], "is a directory"),
    ],
)
def test_bad_options_exit_2(args, words):
    done = subprocess.run(
        _command(*args),
        cwd=ROOT,
        env=_env(),
        capture_output=True,
        text=True,
        timeout=30,
    )
    assert done.returncode == 2, done.stderr
    assert words in done.stderr and done.stdout == ""


def test_help_shows_defaults_and_the_cfd_presets_are_the_flows():
    from jaxflow.envs.cylinders import PRESETS

    assert tc.CFD_PRESETS == PRESETS
    text = " ".join(tcli._parser().format_help().split())
    for words in ("(default: 40.0)", "{paper,published_code}", "--sensor-noise",
                  "--cells-per-d", "--restore K", "(default: voltage)"):
        assert words in text, words


def test_log_and_json_of_the_drive_mode(fake_agent, tmp_path):
    log, out = tmp_path / "lab.jsonl", tmp_path / "episodes.json"
    log.write_text('{"event": "earlier"}\n')
    args = ["--drive-agent", fake_agent.url, "--episodes", "1", "--lockstep",
            "--tow-s", "1", "--still-s", "0.5", "--updates", "3", "--log", str(log),
            "--json", str(out), "--no-progress"]
    done = subprocess.run(_command(*args), cwd=ROOT, env=_env(), capture_output=True,
                          text=True, timeout=60)
    assert done.returncode == 0, done.stderr
    assert done.stdout == ""  # --no-progress: no line per episode
    assert [r["kind"] for r in json.loads(out.read_text())] == ["train"]
    events = read_log(log)
    assert events[0] == {"event": "earlier"} and len(events) > 1  # appended


def test_token_is_required_when_given(tmp_path):
    with emulator("--lockstep", env=_env(JAXFLOW_TOKEN="s3cret")) as url:
        with pytest.raises(xmlrpc.client.ProtocolError) as info:
            rpc.connect(url).tank.info()
        assert info.value.errcode == 401
        with pytest.raises(xmlrpc.client.ProtocolError):
            rpc.connect(url, token="wrong").tank.info()
        assert rpc.connect(url, token="s3cret").tank.info()["protocol"] == "T1"


# -- protocol A: the lab client ------------------------------------------------------


class FakeAgent:
    """A protocol A agent server that records its calls and answers a fixed action."""

    def __init__(self, action=(-1.0, 1.0), bad_reply=None, bad_at=3):
        self.calls: list[tuple] = []
        self.decoded: list[np.ndarray] = []
        self.action = action
        self.bad_reply = bad_reply
        self.bad_at = bad_at
        self.tare = None
        self.facts, self.cal = tp.TankFacts(), tcal.example_calibration()
        self.server = rpc.Server("127.0.0.1", 0)
        for name in (
            "init",
            "start_episode",
            "request_stochastic_action",
            "request_deterministic_action",
            "train",
            "save",
            "save_eval",
        ):
            self.server.register_function(getattr(self, name), name)
        self.thread = threading.Thread(
            target=self.server.serve_forever,
            kwargs={"poll_interval": 0.05},
            daemon=True,
        )
        self.thread.start()
        self.url = f"http://127.0.0.1:{self.server.port}/"

    def close(self):
        self.server.shutdown()
        self.server.server_close()

    def init(self, k):
        self.calls.append(("init", k))
        return k >= 0

    def start_episode(self, tare):
        self.calls.append(
            ("start_episode", "volts" if isinstance(tare, list) else tare)
        )
        self.tare = tare if isinstance(tare, list) else None
        return True

    def _act(self, name, payload):
        self.calls.append((name, type(payload).__name__))
        if isinstance(payload, list):
            self.decoded.append(
                tcal.volts_to_coefficients(payload, self.cal, self.facts, self.tare)
            )
        else:
            cl, cd = (float(x) for x in payload.split("_"))
            self.decoded.append(np.array([cl, cd]))
        n = sum(c[0] == name for c in self.calls)
        if self.bad_reply is not None and n == self.bad_at:
            if self.bad_reply == "fault":
                raise rpc.fault(protocol.BAD_ARGUMENT, "the agent does not like this")
            return self.bad_reply
        if isinstance(payload, list):
            return list(self.action)
        return f"{self.action[0]!r}_{self.action[1]!r}"

    def request_stochastic_action(self, payload):
        return self._act("request_stochastic_action", payload)

    def request_deterministic_action(self, payload):
        return self._act("request_deterministic_action", payload)

    def train(self, steps):
        self.calls.append(("train", steps))
        return True

    def save(self, k):
        self.calls.append(("save", k))
        return True

    def save_eval(self, episode, repeat):
        self.calls.append(("save_eval", episode, repeat))
        return True


@pytest.fixture
def fake_agent(request):
    agent = FakeAgent(**getattr(request, "param", {}))
    yield agent
    agent.close()


SHORT = tp.TankFacts(tow_s=1.0, still_s=0.5, reset_s=0.0)


def test_drive_agent_voltage_mode(fake_agent):
    results = tl.drive_agent(
        fake_agent.url, 2, facts=SHORT, updates=7, eval_every=2, lockstep=True, seed=3
    )
    act = "request_stochastic_action"
    det = "request_deterministic_action"
    episode = [("start_episode", "volts")] + [(act, "list")] * 5
    assert fake_agent.calls == (
        [("init", -1)]
        + episode
        + [("train", 7), ("save", 0)]
        + episode
        + [("train", 7), ("save", 0)]
        + [("start_episode", "volts")]
        + [(det, "list")] * 5
        + [("save_eval", 2, 0)]
    )
    assert [r["kind"] for r in results] == ["train", "train", "eval"]
    assert [r["episode"] for r in results] == [1, 2, 2]
    assert all(r["steps"] == 5 for r in results)
    # What the agent decoded from the volts (with its tare) is what the tank measured.
    decoded = np.array(fake_agent.decoded)
    for i, r in enumerate(results):
        mean = decoded[5 * i : 5 * (i + 1)].mean(axis=0)
        assert mean == pytest.approx([r["cl"], r["cd"]], abs=1e-9)
        assert math.isfinite(r["return"]) and r["wall"] >= 0


def test_drive_agent_string_mode_and_resume(fake_agent):
    results = tl.drive_agent(
        fake_agent.url,
        1,
        facts=SHORT,
        mode="string",
        lockstep=True,
        resume_from=4,
        updates=2,
    )
    assert fake_agent.calls[0] == ("init", 4)
    assert results[0]["episode"] == 5
    assert fake_agent.calls[1] == ("start_episode", -1)
    assert fake_agent.calls[2] == ("request_stochastic_action", "str")
    decoded = np.array(fake_agent.decoded)
    assert decoded.mean(axis=0) == pytest.approx(
        [results[0]["cl"], results[0]["cd"]], rel=1e-12
    )


@pytest.mark.parametrize(
    "fake_agent, words",
    [
        (dict(bad_reply="fault"), "faulted"),
        (dict(bad_reply=[0.1]), "list"),
        (dict(bad_reply=[0.1, math.nan]), "a2"),
        (dict(bad_reply=[1.5, 0.0]), "a1"),
        (dict(bad_reply=["0.1", 0.2]), "numbers"),
        (dict(bad_reply=[True, 0.2]), "numbers"),
        (dict(bad_reply="0.1_0.2"), "list"),
    ],
    indirect=["fake_agent"],
)
def test_drive_agent_stops_on_a_bad_reply(fake_agent, words):
    with pytest.raises(tl.AgentError, match=words) as info:
        tl.drive_agent(fake_agent.url, 2, facts=SHORT, lockstep=True)
    assert "request_stochastic_action" in str(info.value)
    # Nothing after the bad reply: no zero-rotation fallback, no training.
    assert fake_agent.calls[-1] == ("request_stochastic_action", "list")
    assert sum(c[0] == "request_stochastic_action" for c in fake_agent.calls) == 3


@pytest.mark.parametrize(
    "fake_agent",
    [
        dict(bad_reply="0.1"),
        dict(bad_reply="a_b"),
        dict(bad_reply="nan_0"),
        dict(bad_reply=[0.1, 0.2]),
    ],
    indirect=True,
)
def test_drive_agent_string_mode_refuses_malformed_actions(fake_agent):
    with pytest.raises(tl.AgentError, match="request_stochastic_action"):
        tl.drive_agent(fake_agent.url, 1, facts=SHORT, lockstep=True, mode="string")


def test_drive_agent_from_the_command_line(fake_agent, tmp_path):
    log = tmp_path / "lab.jsonl"
    done = subprocess.run(
        _command(
            "--drive-agent",
            fake_agent.url,
            "--episodes",
            "1",
            "--lockstep",
            "--tow-s",
            "1",
            "--still-s",
            "0.5",
            "--updates",
            "3",
            "--log",
            str(log),
        ),
        cwd=ROOT,
        env=_env(),
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert done.returncode == 0, done.stderr
    result = json.loads(done.stdout.splitlines()[-1])
    assert result["steps"] == 5 and result["kind"] == "train"
    assert ("train", 3) in fake_agent.calls
    assert {e["event"] for e in read_log(log)} >= {"init", "start_episode"}


@pytest.mark.parametrize(
    "fake_agent", [dict(bad_reply="fault", bad_at=1)], indirect=True
)
def test_drive_agent_command_line_fails_loudly(fake_agent):
    done = subprocess.run(
        _command(
            "--drive-agent",
            fake_agent.url,
            "--episodes",
            "1",
            "--lockstep",
            "--tow-s",
            "1",
            "--still-s",
            "0.5",
        ),
        cwd=ROOT,
        env=_env(),
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert done.returncode == 1
    assert "faulted on request_stochastic_action" in done.stderr


@pytest.mark.parametrize(
    "x, text",
    [
        (0.123, "0.123"),
        (1.171, "1.171"),
        (1.2e-4, "1.2E-4"),
        (100.0, "100.0"),
        (1e7, "1.0E7"),
        (9999999.0, "9999999.0"),
        (0.001, "0.001"),
        (0.00099, "9.9E-4"),
        (-0.0, "-0.0"),
        (0.0, "0.0"),
        (-2.5, "-2.5"),
        (12345678.9, "1.23456789E7"),
        (1e-300, "1.0E-300"),
        (math.nan, "NaN"),
        (-math.inf, "-Infinity"),
    ],
)
def test_java_double_str(x, text):
    assert tl.java_double_str(x) == text


@given(st.floats(allow_nan=False, allow_infinity=False))
def test_java_double_str_round_trips(x):
    text = tl.java_double_str(x)
    assert float(text) == x
    assert ("E" in text) == (not (1e-3 <= abs(x) < 1e7) and x != 0)


# -- the CFD backend -----------------------------------------------------------------


class _FakeFlowEnv:
    """Stands in for CylinderEnv: Cd = 1 + eps1 - eps2 / 10, Cl = eps1 + eps2."""

    def __init__(self, task, progress=True):
        import jax.numpy as jnp

        from jaxflow.envs.cylinders import EnvParams

        self.jnp = jnp
        self.task = task
        self.default_params = EnvParams(eps_max=5.0)

    def reset(self, key, params):
        return self.jnp.zeros(2), self.jnp.zeros(())

    def step(self, key, state, action, params):
        eps = action * params.eps_max
        cd, cl = 1.0 + eps[0] - eps[1] / 10, eps[0] + eps[1]
        info = {"cd": cd, "cl": cl, "blew_up": ~self.jnp.isfinite(cd)}
        return self.jnp.stack([cd, cl]), state + 1, 0.0, False, False, info


def test_cfd_backend_wraps_the_flow_environment(monkeypatch):
    from jaxflow.envs import cylinders

    monkeypatch.setattr(cylinders, "make_cylinder_env", _FakeFlowEnv)
    facts = tp.TankFacts(tow_s=0.3, still_s=0.1)
    backend = tc.CfdBackend(facts, 0, noise_std=0.0, cells_per_d=8)
    assert backend.eps_max == 5.0
    out = backend.advance(0.2, -0.4)
    assert out["samples"].shape == (100, 2)
    assert out["cd"] == pytest.approx(1.0 + 1.0 + 0.2, rel=1e-6)
    assert out["cl"] == pytest.approx(1.0 - 2.0, rel=1e-6)
    emu = te.TankEmulator(facts, backend, lockstep=True)
    try:
        emu.tank_start_episode()
        outs = [emu.tank_step(0.2, -0.4) for _ in range(3)]
        assert [o["live"] for o in outs] == [False, True, True]
        assert outs[0]["cd"] == pytest.approx(1.0, abs=1e-6)  # held still
        assert outs[-1]["done"]
    finally:
        emu.close()


@pytest.mark.slow
def test_cfd_backend_tow():
    # 24 cells per D: the paper preset's developed wake is usually cached already.
    args = ["--backend", "cfd", "--lockstep", "--tow-s", "1", "--still-s", "0.5"]
    with emulator(*args, "--sensor-noise", "0", startup_s=900) as url:
        proxy = rpc.connect(url, timeout=600)
        assert proxy.tank.info()["eps_max"] == pytest.approx(5.0)
        proxy.tank.start_episode()
        outs = [proxy.tank.step(-1.0, 1.0) for _ in range(10)]
        assert outs[-1]["done"] and sum(o["live"] for o in outs) == 5
        assert all(math.isfinite(o["cd"]) and abs(o["cd"]) < 5 for o in outs)
        # Held still, the paper preset's developed wake (Cd0 2.19); at the drag
        # optimum its main-cylinder drag falls (toward the -1.58 of the static map).
        assert outs[0]["cd"] == pytest.approx(2.19, abs=0.3)
        assert outs[-1]["cd"] < outs[4]["cd"] - 0.3
