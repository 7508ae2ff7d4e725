"""The force sensor's volts (``jaxflow.tank.calibration``, decoded by
``jaxflow.tank.protocol``): the conversion to coefficients and back (by hand and
fuzzed round trips), its refusal of every malformed input, and the calibration file's
formats and errors.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from tank_testing import FUZZ

from jaxflow.tank import calibration as tcal
from jaxflow.tank import protocol as tp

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
    got = tp.volts_to_coefficients(volts, cal, facts, tare=rest)
    np.testing.assert_allclose(got, want, atol=1e-9, rtol=0)
    tare = tp.volts_to_coefficients(rest, cal, facts)
    got2 = tp.volts_to_coefficients(volts, cal, facts, tare=tare)
    np.testing.assert_allclose(got2, want, atol=1e-9, rtol=0)


def test_volts_conversion_by_hand():
    facts = tp.TankFacts()
    cal = np.eye(6)
    # One lbf of lift on channel 0, two of drag on channel 1, for two samples each.
    volts = [1.0, 1.0, 2.0, 2.0] + [0.0] * 8
    cl, cd = tp.volts_to_coefficients(volts, cal, facts)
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
        out = tp.volts_to_coefficients(volts, cal, facts, tare=tare)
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
        tp.volts_to_coefficients([0.0] * 6, cal, tp.TankFacts(), tare=tare)


# -- the calibration file ------------------------------------------------------------


def test_load_calibration_formats(tmp_path):
    cal = tcal.example_calibration()
    spaced = tmp_path / "spaced.txt"
    np.savetxt(spaced, cal, header="ATI Gamma, serial 0000 (made up)")
    np.testing.assert_allclose(tp.load_calibration(spaced), cal, rtol=1e-15)
    commas = tmp_path / "commas.csv"
    rows = "\n".join(
        ", ".join(repr(float(x)) for x in row) + "  # row, with a comma" for row in cal
    )
    commas.write_text("# volts -> lbf, lbf-in\n" + rows + "\n")
    np.testing.assert_array_equal(tp.load_calibration(commas), cal)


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
        tp.load_calibration(path)
    assert "cal.txt" in str(info.value)


def test_load_calibration_missing_file(tmp_path):
    with pytest.raises(ValueError, match="nope.txt"):
        tp.load_calibration(tmp_path / "nope.txt")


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
        cal = tp.load_calibration(path)
    except ValueError as err:
        assert "fuzz.cal" in str(err)
        return
    assert cal.shape == (6, 6) and np.all(np.isfinite(cal))
    assert np.linalg.cond(cal) < 1e10


def test_example_calibration_is_well_conditioned():
    cal = tcal.example_calibration()
    assert cal.shape == (6, 6) and np.linalg.cond(cal) < 20
    np.testing.assert_array_equal(cal, tcal.example_calibration())
