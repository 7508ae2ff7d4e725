"""Protocol T's payloads (``jaxflow.tank.protocol``): the rig's facts
(``tank.info``), the action check and the replies' checks that the tank and the
agent's environment share (``docs/tank_protocol.md``).
"""

from __future__ import annotations

import math

import pytest
from hypothesis import given
from hypothesis import strategies as st
from tank_testing import FUZZ

from jaxflow.tank import protocol as tp

# -- the rig's facts -----------------------------------------------------------------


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


# -- the payload checks ---------------------------------------------------------------


@pytest.mark.parametrize(
    "args, want",
    [((0.5, -1.0), (0.5, -1.0)), ((1, -1), (1.0, -1.0)), ((0, -0.0), (0.0, -0.0))],
)
def test_check_action_takes_two_numbers_in_the_box(args, want):
    got = tp.check_action(args)
    assert got == want and all(type(a) is float for a in got)


@pytest.mark.parametrize(
    "args, words",
    [
        ((math.nan, 0.0), "a1 must be a finite number in [-1, 1]"),
        ((0.0, math.inf), "a2 must be"),
        ((1.0001, 0.0), "got 1.0001"),
        ((True, 0.0), "got bool"),
        (("0.1", 0.2), "got str"),
        ((0.1, None), "got NoneType"),
        ((10**400, 0.0), "a1 must be"),  # an XML-RPC <int> of any length
        ((0.1,), "takes two arguments (a1, a2), and the lease as a third"),
        ((0.1, 0.2, 0.3), "got 3"),
    ],
)
def test_check_action_refuses_with_the_argument_named(args, words):
    with pytest.raises(tp.PayloadError) as info:
        tp.check_action(args)
    assert words in str(info.value)
    assert isinstance(info.value, ValueError)  # callers catching ValueError still do


NUMBERS = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True),
    st.integers(-(10**400), 10**400),
    st.booleans(),
    st.text(max_size=3),
    st.none(),
)


@FUZZ
@given(args=st.lists(NUMBERS, max_size=3))
def test_check_action_fuzzed(args):
    valid = len(args) == 2 and all(
        type(a) in (int, float) and -1 <= a <= 1 and not math.isnan(a) for a in args
    )
    try:
        got = tp.check_action(args)
    except tp.PayloadError:
        assert not valid, args
        return
    assert valid and got == tuple(float(a) for a in args)


@pytest.mark.parametrize(
    "args, n, want",
    [
        ((0.1, 0.2, "x"), 2, ((0.1, 0.2), "x")),
        ((0.1, 0.2), 2, ((0.1, 0.2), None)),
        ((0.1, 0.2, 0.3), 2, ((0.1, 0.2, 0.3), None)),  # not a string: not a lease
        (("x",), 2, (("x",), None)),
        (("x",), 0, ((), "x")),
        ((), 0, ((), None)),
        ((1,), 0, ((1,), None)),
    ],
)
def test_split_lease_takes_a_string_in_the_extra_place_only(args, n, want):
    assert tp.split_lease(args, n) == want


GOOD_STEP = {"t": 0.1, "cd": 1.171, "cl": 0.0, "live": False, "done": False}


def test_check_step_reply_keeps_the_fields_of_the_table():
    assert tp.check_step_reply(GOOD_STEP) == GOOD_STEP
    # An extra field is the tank's own; XML-RPC ints are numbers.
    got = tp.check_step_reply({**GOOD_STEP, "t": 4, "volts": [0.1]})
    assert got == {**GOOD_STEP, "t": 4.0} and type(got["t"]) is float


@pytest.mark.parametrize(
    "reply, words",
    [
        ([0.1, 1.0], "must be a struct, got list"),
        ({k: v for k, v in GOOD_STEP.items() if k != "cd"}, "lacks ['cd']"),
        ({**GOOD_STEP, "cd": math.nan}, "cd must be a finite number, got nan"),
        ({**GOOD_STEP, "cl": "0.1"}, "cl must be a finite number, got str"),
        ({**GOOD_STEP, "t": True}, "t must be a finite number, got bool"),
        ({**GOOD_STEP, "t": -0.1}, "t must be >= 0"),
        ({**GOOD_STEP, "live": 1}, "live must be a boolean, got 1"),
        ({**GOOD_STEP, "done": "no"}, "done must be a boolean, got str"),
    ],
)
def test_check_step_reply_refuses_with_the_field_named(reply, words):
    with pytest.raises(tp.PayloadError, match="tank.step") as info:
        tp.check_step_reply(reply)
    assert words in str(info.value)


@pytest.mark.parametrize(
    "reply, want",
    [
        ({"episode": 3}, (3, None)),  # a tank that leases no tows
        ({"episode": 3, "lease": "ab12"}, (3, "ab12")),
    ],
)
def test_check_start_reply(reply, want):
    assert tp.check_start_reply(reply) == want


@pytest.mark.parametrize(
    "reply, words",
    [
        ({}, "episode must be an int, got NoneType"),
        ({"episode": True}, "episode must be an int, got bool"),
        ({"episode": 1.0}, "episode must be an int, got 1.0"),
        ({"episode": 1, "lease": ""}, "lease must be a non-empty string, got an empty"),
        ({"episode": 1, "lease": 7}, "lease must be a non-empty string, got 7"),
        ("ok", "must be a struct, got str"),
    ],
)
def test_check_start_reply_refuses(reply, words):
    with pytest.raises(tp.PayloadError, match="tank.start_episode") as info:
        tp.check_start_reply(reply)
    assert words in str(info.value)


def test_check_info_takes_the_rigs_facts():
    info = tp.TankFacts().info()
    assert tp.check_info(info) is info  # reset_s, an extra field, kept
    ints = {**info, "control_hz": 10, "still_s": 0}  # XML-RPC ints are numbers
    assert tp.check_info(ints) == ints


@pytest.mark.parametrize(
    "change, words",
    [
        ({"protocol": "T2"}, "speaks protocol 'T2', not T1"),
        ({"eps_max": math.nan}, "eps_max must be a finite number > 0, got nan"),
        ({"U": 0.0}, "U must be a finite number > 0"),
        ({"rho": True}, "rho must be a finite number > 0, got bool"),
        ({"D": "0.05"}, "D must be a finite number > 0, got str"),
        ({"still_s": -1.0}, "still_s must be a finite number >= 0"),
        ({"still_s": 40.0}, "still_s (40.0) must be below tow_s (40.0)"),
    ],
)
def test_check_info_refuses_with_the_field_named(change, words):
    with pytest.raises(tp.PayloadError, match="tank.info") as info:
        tp.check_info({**tp.TankFacts().info(), **change})
    assert words in str(info.value)


@pytest.mark.parametrize("field", tp.TANK_INFO_FIELDS)
def test_check_info_names_a_missing_field(field):
    info = {k: v for k, v in tp.TankFacts().info().items() if k != field}
    with pytest.raises(tp.PayloadError, match=rf"lacks \['{field}'\]"):
        tp.check_info(info)
    with pytest.raises(tp.PayloadError, match="must be a struct"):
        tp.check_info([info])
