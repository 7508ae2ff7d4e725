"""The force sensor's raw voltages and the coefficients they stand for (protocol A).

Fan et al. (2020), Appendix: an ATI Gamma six-axis sensor read by the DAQ board; the
published agent server converted its six channels with a 6x6 calibration matrix to
pounds-force, then newtons, then coefficients with 0.5 rho U^2 D L, after taring at
rest before each tow. Protocol A's payloads (``../shared/TANK_PROTOCOL.md``) carry such
voltages, so both its server (``agents.serve``) and its client
(``jaxflow.tank.lab``) convert through here.
"""

from __future__ import annotations

import io
import pathlib
from collections.abc import Sequence

import numpy as np

from jaxflow.tank.protocol import TankFacts, is_real

#: Newtons per pound-force (the ATI calibration gives lbf and lbf-inch).
NEWTONS_PER_LBF = 4.44822
#: Channels of the six-axis force/torque sensor.
CHANNELS = 6


def _check_calibration(calibration, where: str = "calibration") -> np.ndarray:
    try:
        cal = np.asarray(calibration, dtype=float)
    except (TypeError, ValueError) as err:
        raise ValueError(f"{where} must be a 6x6 matrix of numbers: {err}") from None
    if cal.shape != (CHANNELS, CHANNELS):
        raise ValueError(f"{where} must be a 6x6 matrix, got shape {cal.shape}")
    if not np.all(np.isfinite(cal)):
        raise ValueError(f"{where} has non-finite entries")
    return cal


def _check_facts(facts) -> TankFacts:
    if not isinstance(facts, TankFacts):
        raise ValueError(f"facts must be a TankFacts, got {type(facts).__name__}")
    return facts


def _channel_means(volts, what: str) -> np.ndarray:
    """Per-channel means (6,) of a flat, channel-major list of 6 n raw volts."""
    if isinstance(volts, np.ndarray):
        if volts.ndim != 1 or volts.dtype.kind not in "iuf":
            raise ValueError(
                f"{what} must be a flat list of numbers, got an array of shape "
                f"{volts.shape} and dtype {volts.dtype}"
            )
        values = volts.astype(float)
    else:
        if isinstance(volts, str | bytes | bytearray) or not isinstance(
            volts, Sequence
        ):
            raise ValueError(
                f"{what} must be a flat list of numbers, got {type(volts).__name__}"
            )
        for i, x in enumerate(volts):
            if not is_real(x):
                raise ValueError(
                    f"{what}[{i}] must be a number, got {type(x).__name__} {x!r:.40}"
                )
        try:
            values = np.array([float(x) for x in volts], dtype=float)
        except OverflowError:  # an XML-RPC <int> may be arbitrarily long
            raise ValueError(f"{what} has a number too large for a float") from None
    n = len(values)
    if n == 0 or n % CHANNELS:
        raise ValueError(
            f"{what} must hold 6 channels of n samples (a positive multiple of 6 "
            f"values, channel-major), got {n} values"
        )
    bad = np.flatnonzero(~np.isfinite(values))
    if bad.size:
        raise ValueError(
            f"{what} has {bad.size} non-finite value(s), the first at index {bad[0]}"
        )
    with np.errstate(over="ignore", invalid="ignore"):  # checked by the caller
        return values.reshape(CHANNELS, n // CHANNELS).mean(axis=1)


def volts_to_coefficients(
    volts: Sequence[float],
    calibration: np.ndarray,
    facts: TankFacts,
    tare: np.ndarray | None = None,
) -> np.ndarray:
    """``(Cl, Cd)`` from one control interval of raw sensor volts, as the published
    server computes them (``shared/TANK_PROTOCOL.md``, protocol A; Fan et al. 2020,
    eq. 1).

    ``volts`` is flat and channel-major (six channels of n samples): each channel is
    averaged, the 6x6 ``calibration`` maps the six means to loads in lbf and lbf-inch,
    whose rows 0 and 1 are (lift, drag); times 4.44822 N/lbf, divided by
    0.5 rho U^2 D L. ``tare`` is subtracted: either the carriage-at-rest coefficients
    ``(Cl, Cd)`` (shape (2,), e.g. this function applied to the tare volts), or the
    tare's raw volts themselves (a flat channel-major list of 6 m values, m >= 1;
    averaged per channel and subtracted before calibration, the same by linearity).

    Returns a (2,) float array ``(cl, cd)``; raises ValueError naming what is wrong.
    """
    facts = _check_facts(facts)
    cal = _check_calibration(calibration)
    means = _channel_means(volts, "volts")
    offset = np.zeros(2)
    if isinstance(tare, np.ndarray) and tare.shape == (2,):
        if tare.dtype.kind not in "iuf" or not np.all(np.isfinite(tare)):
            raise ValueError("tare (Cl, Cd) must be two finite numbers")
        offset = tare.astype(float)
    elif tare is not None:
        # Anything else must be the tare's raw volts; a plain list of two is refused
        # (not guessed at) by the multiple-of-6 check, whose message says so.
        tare_means = _channel_means(tare, "tare (raw volts, or a (2,) array)")
        with np.errstate(over="ignore", invalid="ignore"):
            means = means - tare_means
    with np.errstate(over="ignore", invalid="ignore"):
        loads = cal @ means  # lbf and lbf-inch; rows 0, 1: lift, drag
        coeffs = loads[:2] * NEWTONS_PER_LBF / facts.force_scale - offset
    if not np.all(np.isfinite(coeffs)):
        # Finite but absurd volts can overflow; refuse rather than hand on inf.
        raise ValueError("volts are too large: the coefficients overflow")
    return coeffs


def coefficients_to_volts(
    cd_cl_samples,
    calibration: np.ndarray,
    facts: TankFacts,
    offset=None,
) -> list[float]:
    """The raw volts a sensor with ``calibration`` would read for per-sample
    ``(Cd, Cl)`` (shape (n, 2)): the inverse of :func:`volts_to_coefficients`.

    Loads are (lift, drag, 0, 0, 0, 0) in lbf (the other axes unloaded), volts =
    calibration^-1 loads + ``offset`` (the sensor's zero, six volts; default 0).
    Returns a flat, channel-major list of 6 n Python floats, as the lab client sends.
    """
    facts = _check_facts(facts)
    cal = _check_calibration(calibration)
    s = np.asarray(cd_cl_samples, dtype=float)
    if s.ndim != 2 or s.shape[1] != 2 or s.shape[0] < 1:
        raise ValueError(f"cd_cl_samples must have shape (n, 2), got {s.shape}")
    if not np.all(np.isfinite(s)):
        raise ValueError("cd_cl_samples must be finite")
    off = np.zeros(CHANNELS) if offset is None else np.asarray(offset, dtype=float)
    if off.shape != (CHANNELS,) or not np.all(np.isfinite(off)):
        raise ValueError(f"offset must be 6 finite volts, got shape {off.shape}")
    loads = np.zeros((CHANNELS, s.shape[0]))
    lbf = facts.force_scale / NEWTONS_PER_LBF
    loads[0] = s[:, 1] * lbf  # lift
    loads[1] = s[:, 0] * lbf  # drag
    volts = np.linalg.solve(cal, loads) + off[:, None]  # (6, n): channel-major rows
    return volts.reshape(-1).tolist()


def load_calibration(path) -> np.ndarray:
    """The sensor's 6x6 calibration matrix (volts -> lbf, lbf-inch) from a text file.

    ``#`` starts a comment; numbers are separated by commas or whitespace. Raises
    ValueError naming the file if it cannot be read, is not 6x6, has non-finite
    entries or is singular (condition number above 1e10).
    """
    path = pathlib.Path(path)
    try:
        text = path.read_text()
    except (OSError, UnicodeDecodeError) as err:
        raise ValueError(f"cannot read calibration file {str(path)!r}: {err}") from None
    # Comma- or whitespace-separated: make it whitespace, but keep comments intact
    # (a comma inside a comment must not matter).
    lines = [line.partition("#")[0].replace(",", " ") for line in text.splitlines()]
    if not any(line.strip() for line in lines):
        raise ValueError(
            f"calibration file {str(path)!r} holds no numbers; expected a 6x6 matrix"
        )
    try:
        cal = np.loadtxt(io.StringIO("\n".join(lines)), dtype=float, ndmin=2)
    except ValueError as err:
        raise ValueError(
            f"calibration file {str(path)!r} is not a table of numbers: {err}"
        ) from None
    if cal.shape != (CHANNELS, CHANNELS):
        raise ValueError(
            f"calibration file {str(path)!r} must hold a 6x6 matrix, got shape "
            f"{cal.shape}"
        )
    if not np.all(np.isfinite(cal)):
        raise ValueError(f"calibration file {str(path)!r} has non-finite entries")
    with np.errstate(all="ignore"):
        cond = np.linalg.cond(cal)
    if not (np.isfinite(cond) and cond < 1e10):
        raise ValueError(
            f"calibration file {str(path)!r} holds a singular (or nearly singular) "
            f"matrix: condition number {cond:.3g}"
        )
    return cal


def example_calibration() -> np.ndarray:
    """A fixed, well-conditioned 6x6 calibration of our own (not ATI's): gains in lbf
    per volt (forces) and lbf-inch per volt (torques) on the diagonal, a few per cent
    of cross-talk off it, as in a real six-axis sensor's matrix."""
    gains = np.array([2.5, 2.5, 7.5, 12.0, 12.0, 12.0])
    k = np.arange(CHANNELS)
    # A deterministic, asymmetric cross-talk pattern in [-0.03, 0.03].
    cross = 0.03 * np.sin(1.0 + 2.0 * k[:, None] + 3.0 * k[None, :])
    np.fill_diagonal(cross, 0.0)
    return gains[:, None] * (np.eye(CHANNELS) + cross)
