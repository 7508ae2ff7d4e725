"""Protocol A's lab client (``jaxflow.tank.lab``): ``drive_agent`` against a fake
agent server (``tests/fake_agent.py``) in both encodings of ``docs/tank_protocol.md``
(the voltage list and the ``"Cl_Cd"`` string, numbers as Java prints them), and its
refusal of every malformed reply.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from fake_agent import FakeAgent
from hypothesis import given
from hypothesis import strategies as st

from jaxflow.tank import lab as tl
from jaxflow.tank import protocol as tp


@pytest.fixture
def fake_agent(request):
    agent = FakeAgent(**getattr(request, "param", {}))
    yield agent
    agent.close()


SHORT = tp.TankFacts(tow_s=1.0, still_s=0.5, reset_s=0.0)


# -- drive_agent ---------------------------------------------------------------------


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


# -- numbers as Java prints them -----------------------------------------------------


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
    assert tp.java_double_str(x) == text


@given(st.floats(allow_nan=False, allow_infinity=False))
def test_java_double_str_round_trips(x):
    text = tp.java_double_str(x)
    assert float(text) == x
    assert ("E" in text) == (not (1e-3 <= abs(x) < 1e7) and x != 0)
