"""The force sensor's raw voltages and the coefficients they stand for (protocol A).

Fan et al. (2020), Appendix: an ATI Gamma six-axis sensor read by the DAQ board; the
published agent server converted its six channels with a 6x6 calibration matrix to
pounds-force, then newtons, then coefficients with 0.5 rho U^2 D L, after taring at
rest before each tow. Protocol A's payloads (``docs/tank_protocol.md``) carry such
voltages; their decoding lives in ``jaxflow.tank.protocol`` (the voltage-list check,
``volts_to_coefficients``, ``load_calibration``) and this module adds the lab side's
encoding (:func:`coefficients_to_volts`) and an example calibration.
"""

from __future__ import annotations

import numpy as np

# Protocol A's decoding (the voltage-list check, the conversion, the calibration
# file) is written once in the protocol, where the agent server, which may import
# nothing else of this package, reads it; this module keeps the lab side's encoding.
from jaxflow.tank.protocol import (
    CHANNELS,
    NEWTONS_PER_LBF,
    TankFacts,
    check_calibration,
    check_facts,
)


def coefficients_to_volts(
    cd_cl_samples,
    calibration: np.ndarray,
    facts: TankFacts,
    offset=None,
) -> list[float]:
    """The raw volts a sensor with ``calibration`` would read for per-sample
    ``(Cd, Cl)`` (shape (n, 2)): the inverse of
    :func:`jaxflow.tank.protocol.volts_to_coefficients`.

    Loads are (lift, drag, 0, 0, 0, 0) in lbf (the other axes unloaded), volts =
    calibration^-1 loads + ``offset`` (the sensor's zero, six volts; default 0).
    Returns a flat, channel-major list of 6 n Python floats, as the lab client sends.
    """
    facts = check_facts(facts)
    cal = check_calibration(calibration)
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
