"""A fast surrogate of the paper's towing tank, matched to its published tank results.

Fan, Yang, Triantafyllou & Karniadakis (2020), "Reinforcement learning for active flow
control in experiments", §2 and Appendix: a cylinder of D = 5.08 cm with two control
cylinders (d = D/8) towed at U = 0.2 m/s (Re_D 10,160) through water for 40 s, the
first 4 s with the control cylinders still; an ATI Gamma six-axis sensor sampled at
1000 Hz by the DAQ board, control at 10 Hz, a two-minute pause between tows.

This module is pure numpy. It is **a surrogate, not a fit to data**: the functions below
were chosen so that a handful of numbers the paper reports come out exactly, and shaped
plausibly in between. What it reproduces (its calibration targets):

* the static map of Fig. 3 (:func:`static_coefficients`). With ``x1 = eps1/eps_max``,
  ``x2 = eps2/eps_max`` in [-1, 1]^2, ``u = (x2 - x1)/2`` (the anti-diagonal component,
  +1 at the drag optimum ``x2 = -x1 = 1``) and ``v = (x1 + x2)/2``::

      Cd = 1.171 - 0.451 g(u) + 0.10 v^2             (u >= 0)
      Cd = 1.171 - 0.2255 u + 0.3035 u^2 + 0.10 v^2  (u <  0)
      g(u) = 0.5 u - 0.40663 u^2 + 0.90663 u^3
      Cl = 0.8 v

  giving Cd0 = 1.171 at rest (the star of Fig. 3a), the minimum Cd* = 0.72 at
  eps2 = -eps1 = eps_max (with Cl = 0), the maximum 1.70 at eps1 = -eps2 = eps_max (the
  "1.7 to 0.72" of §3.1), and Cl = 0 along the anti-diagonal (the dashed contour of
  Fig. 3b). The drag falls at first order from rest (g'(0) = 0.5; Cd is smooth,
  C^1, across u = 0), as the measured trend along eps2 = -eps1 does (Fan et al. Fig.
  2c, after Schulmeister et al. 2017); a map flat at rest (Cd quadratic in u, this
  module's first version) hid the direction of improvement from an agent starting
  near zero rotation, and TD3 had not reached 95 % of the reduction after 12 tows
  even without noise (RESULTS.md);
* the power optimum of static control (Fig. 4a, "eps2/eps_max ~ 0.8"): with the
  paper's eta = (Cd0 - Cd) - C_f (pi d/D)(|eps1|^3 + |eps2|^3), C_f = 0.0097 and
  eps_max = 3.66, the anti-diagonal ``x2 = -x1 = s`` gives
  ``eta(s) = 0.451 g(s) - 0.3735 s^3``, largest at s = 0.800: g's two upper
  coefficients are fixed by g(1) = 1 and eta'(0.8) = 0
  (:func:`static_eta`, :func:`best_static_eta`);
* the dynamics of one tow (:class:`TankSurrogate`): a first-order lag (1 s) of the
  forces toward the static map, vortex shedding at St = 0.2 suppressed by control
  (the paper's explanation of the drag reduction), and sensor noise whose 10 Hz
  averages have a std of 0.3 by default (the variance R = 11 that the published
  code's Kalman filter assumes, std 3.32, left TD3 nowhere near the optimum after
  the tows in which the paper's case I converged; see ``DEFAULT_NOISE_STD``);
* the sensor's raw voltages are :mod:`jaxflow.tank.calibration`'s
  (``coefficients_to_volts``, ``volts_to_coefficients``): the published server's
  conversion, a 6x6 calibration matrix to pounds-force, then newtons, then
  coefficients with 0.5 rho U^2 D L.
"""

from __future__ import annotations

import math

import numpy as np

from jaxflow import paper
from jaxflow.tank.protocol import TankFacts, is_real

#: Static map (module docstring) about the drag at rest (``paper.TANK_CD0``): its fall
#: toward the drag optimum, its rise toward the opposite corner, the cost of
#: co-rotation, and the lift slope.
CD_FALL = 0.451  # 1.171 - 0.72
CD_RISE = 0.529  # 1.70 - 1.171
CD_COROTATION = 0.10
#: The rig's eps_max and d/D (protocol.TankFacts).
TANK_EPS_MAX = TankFacts.eps_max
TANK_D_RATIO = TankFacts.d / TankFacts.D  # 1/8
#: g(u) = G1 u + G2 u^2 + G3 u^3 (u >= 0): G1 the first-order fall from rest; G2, G3
#: from g(1) = 1 and the static power optimum eta'(0.8) = 0 with the tank's C_f,
#: eps_max and d/D (module docstring).
G1 = 0.5
G3 = (
    1.92 * 2 * paper.TANK_C_F * math.pi * TANK_D_RATIO * TANK_EPS_MAX**3 / CD_FALL
    - 1.46
) / 0.32 + 0.5
G2 = 1.0 - G1 - G3
CL_SLOPE = 0.8
#: The R of the published code's Kalman filter: variance of the 10 Hz measurements.
PAPER_NOISE_VAR = 11.0
#: Default std of the sensor noise of one 10 Hz average. At the filter's R = 11 (std
#: 3.32) and at 1.0, no case I seed came within 95 % of the drag reduction in 12
#: tows (RESULTS.md, measured on this module's first map), while the paper's case I
#: converged in about 10: its sensor was quieter than R says. 0.3, the size of the
#: shedding's lift oscillation, leaves the filter work to do.
DEFAULT_NOISE_STD = 0.3


# -- the static map --------------------------------------------------------------------


def _check_unit_box(name: str, x) -> np.ndarray:
    arr = np.asarray(x, dtype=float)
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} must be finite (eps / eps_max in [-1, 1])")
    if np.any(np.abs(arr) > 1.0):
        raise ValueError(f"{name} must lie in [-1, 1] (eps / eps_max), got {x!r}")
    return arr


def static_coefficients(x1, x2) -> tuple[np.ndarray, np.ndarray]:
    """Mean ``(Cd, Cl)`` of the tank under constant rotation (Fan et al. 2020, Fig. 3).

    ``x1 = eps1/eps_max``, ``x2 = eps2/eps_max`` in [-1, 1], any broadcastable shapes.
    The surrogate map of the module docstring: ``u = (x2 - x1)/2``, ``v = (x1 + x2)/2``,
    ``Cd = 1.171 - 0.451 g(u)`` (u >= 0) or ``1.171 - 0.2255 u + 0.3035 u^2``
    (u < 0), plus ``0.10 v^2``; ``Cl = 0.8 v``. Calibrated to Cd0 = 1.171, Cd* = 0.72
    at (-1, 1), 1.70 at (1, -1) and the power optimum at 0.8; not a fit to the
    measured map.
    """
    x1 = _check_unit_box("x1", x1)
    x2 = _check_unit_box("x2", x2)
    u = 0.5 * (x2 - x1)
    v = 0.5 * (x1 + x2)
    # Counter-rotation with each outer surface moving downstream (u > 0) reattaches
    # the boundary layer and cuts the drag; the opposite sense widens the wake.
    fall = CD_FALL * u * (G1 + u * (G2 + u * G3))
    # u < 0: the same slope at rest, then up to 1.70 at u = -1.
    rise = -CD_FALL * G1 * u + (CD_RISE - CD_FALL * G1) * u**2
    cd = paper.TANK_CD0 + np.where(u >= 0, -fall, rise) + CD_COROTATION * v**2
    cl = CL_SLOPE * v
    return cd, cl


def static_eta(
    s,
    c_f: float = paper.TANK_C_F,
    *,
    eps_max: float = TANK_EPS_MAX,
    d_ratio: float = TANK_D_RATIO,
) -> np.ndarray:
    """Power-gain efficiency of static control on the anti-diagonal ``eps2 = -eps1 =
    s eps_max`` (Fan et al. 2020, §3.2): ``eta = (Cd0 - Cd) - C_f (pi d/D)(|eps1|^3 +
    |eps2|^3)``.

    With the defaults (the tank's C_f = 0.0097, eps_max = 3.66, d/D = 1/8) this is
    ``0.451 g(s) - 0.3735 s^3`` for s >= 0.
    """
    s = _check_unit_box("s", s)
    cd, _ = static_coefficients(-s, s)
    eps = np.abs(s) * eps_max
    return (paper.TANK_CD0 - cd) - c_f * math.pi * d_ratio * 2.0 * eps**3


def best_static_eta(
    c_f: float = paper.TANK_C_F,
    *,
    eps_max: float = TANK_EPS_MAX,
    d_ratio: float = TANK_D_RATIO,
) -> tuple[float, float]:
    """``(s*, eta*)``: the best static control on the anti-diagonal, in closed form.

    For s >= 0, ``eta = 0.451 g(s) - b s^3`` with ``b = 2 C_f pi (d/D) eps_max^3``:
    a cubic, whose largest value on [0, 1] is at a root of its derivative or at s = 1
    (0.800 for the tank, Fig. 4a's ~0.8); s < 0 only raises the drag.
    """
    b = 2.0 * c_f * math.pi * d_ratio * eps_max**3
    # eta'(s) = 0.451 (G1 + 2 G2 s + 3 G3 s^2) - 3 b s^2
    roots = np.roots([3.0 * (CD_FALL * G3 - b), 2.0 * CD_FALL * G2, CD_FALL * G1])
    candidates = [1.0] + [
        float(r.real) for r in roots if abs(r.imag) < 1e-12 and 0.0 <= r.real <= 1.0
    ]
    etas = [
        float(static_eta(c, c_f, eps_max=eps_max, d_ratio=d_ratio)) for c in candidates
    ]
    i = int(np.argmax(etas))
    return float(candidates[i]), etas[i]


# -- the dynamics of one tow -----------------------------------------------------------


class TankSurrogate:
    """One tow of the surrogate tank, advanced a control interval at a time.

    Physics (module docstring; Fan et al. 2020, §2-3):

    * the mean forces follow the static map of the commanded rotation through a
      first-order lag of time constant ``lag_s`` (the wake takes about a second of tank
      time, ~4 D/U, to re-form after a change of rotation);
    * vortex shedding at ``f = St U / D`` (St = 0.2, 0.787 Hz): Cl oscillates at f with
      amplitude ``shedding_cl``, Cd at 2f with ``shedding_cd``, both scaled by
      ``max(0.2, 1 - 0.8 max(u, 0))`` of the lagged control, because the counter-
      rotating pair suppresses the shedding (the paper's reading of its Fig. 5 and of
      Schulmeister et al. 2017); a random phase per tow;
    * sensor noise drawn per DAQ sample (``daq_hz``), independent in Cd and Cl, with
      per-sample std ``noise_std * sqrt(n_daq)`` so that the average over a control
      interval has std ``noise_std`` (default ``DEFAULT_NOISE_STD``, 0.3; the
      published filter's R = 11, std 3.32, is ``noise_std=math.sqrt(11)``).

    Deterministic given ``seed`` (and the sequence of calls).
    """

    def __init__(
        self,
        facts: TankFacts | None = None,
        seed: int = 0,
        *,
        noise_std: float = DEFAULT_NOISE_STD,
        lag_s: float = 1.0,
        strouhal: float = 0.2,
        shedding_cl: float = 0.3,
        shedding_cd: float = 0.05,
    ):
        self.facts = TankFacts() if facts is None else facts
        if not isinstance(self.facts, TankFacts):
            raise ValueError(
                f"facts must be a TankFacts, got {type(self.facts).__name__}"
            )
        checks = {
            "noise_std": (noise_std, 0.0),
            "shedding_cl": (shedding_cl, 0.0),
            "shedding_cd": (shedding_cd, 0.0),
        }
        for name, (value, low) in checks.items():
            if not (is_real(value) and math.isfinite(value) and value >= low):
                raise ValueError(f"{name} must be a finite number >= 0, got {value!r}")
        for name, value in (("lag_s", lag_s), ("strouhal", strouhal)):
            if not (is_real(value) and math.isfinite(value) and value > 0):
                raise ValueError(f"{name} must be a finite number > 0, got {value!r}")
        if isinstance(seed, bool) or not isinstance(seed, int | np.integer):
            raise ValueError(f"seed must be an integer, got {seed!r}")
        self.noise_std = float(noise_std)
        self.lag_s = float(lag_s)
        self.shedding_hz = float(strouhal) * self.facts.U / self.facts.D
        self.shedding_cl = float(shedding_cl)
        self.shedding_cd = float(shedding_cd)
        self._rng = np.random.default_rng(int(seed))
        # Sample times within an interval, relative to its start: the DAQ reads at the
        # end of each 1 ms slot, so the interval's last sample is at its end.
        n = self.facts.n_daq
        self._tau = (np.arange(n) + 1.0) / self.facts.daq_hz
        self.reset()

    @property
    def sample_std(self) -> float:
        """Per-DAQ-sample noise std: ``noise_std sqrt(n_daq)`` (mean of n iid)."""
        return self.noise_std * math.sqrt(self.facts.n_daq)

    def reset(self) -> None:
        """A new tow: the flow of the cylinders at rest, a fresh shedding phase."""
        cd, cl = static_coefficients(0.0, 0.0)
        # Lagged state: mean Cd, Cl and the anti-diagonal control u that sets how much
        # the shedding is suppressed; all three relax with the same time constant.
        self._state = np.array([float(cd), float(cl), 0.0])
        self._phase = float(self._rng.uniform(0.0, 2.0 * math.pi))
        self.t = 0.0
        self.intervals = 0

    @property
    def samples_recorded(self) -> int:
        """DAQ samples recorded since the tow began."""
        return self.intervals * self.facts.n_daq

    def advance(self, x1: float, x2: float) -> dict:
        """Advance one control interval with rotation ``(x1, x2) = eps / eps_max``.

        Returns ``cd``, ``cl`` (the interval's averages, noise included; Python floats),
        ``samples`` ((n_daq, 2) array of per-sample (cd, cl) with noise), ``cd_clean``,
        ``cl_clean`` and ``clean`` (the same without noise), and ``t`` (tank seconds
        since the tow began, at the interval's end).
        """
        for name, x in (("x1", x1), ("x2", x2)):
            if not (is_real(x) and math.isfinite(x) and -1.0 <= x <= 1.0):
                raise ValueError(
                    f"{name} must be a finite number in [-1, 1] (eps / eps_max), "
                    f"got {x!r}"
                )
        cd_t, cl_t = static_coefficients(x1, x2)
        target = np.array([float(cd_t), float(cl_t), 0.5 * (x2 - x1)])
        # Exact solution of dy/dt = (target - y) / lag over the interval, at each
        # sample: the command is constant within an interval (motors at 10 Hz).
        decay = np.exp(-self._tau / self.lag_s)[:, None]
        lagged = target + (self._state - target) * decay  # (n, 3)
        self._state = lagged[-1].copy()

        times = self.t + self._tau
        theta = 2.0 * math.pi * self.shedding_hz * times + self._phase
        suppression = np.maximum(0.2, 1.0 - 0.8 * np.maximum(lagged[:, 2], 0.0))
        clean = np.empty((len(times), 2))
        # Lift alternates with each shed vortex (f); drag peaks at each one (2f).
        clean[:, 0] = lagged[:, 0] + self.shedding_cd * suppression * np.cos(2 * theta)
        clean[:, 1] = lagged[:, 1] + self.shedding_cl * suppression * np.sin(theta)
        noise = self._rng.standard_normal(clean.shape) * self.sample_std
        samples = clean + noise

        self.t = self.t + self.facts.dt
        self.intervals += 1
        mean = samples.mean(axis=0)
        mean_clean = clean.mean(axis=0)
        return {
            "t": float(self.t),
            "cd": float(mean[0]),
            "cl": float(mean[1]),
            "samples": samples,
            "cd_clean": float(mean_clean[0]),
            "cl_clean": float(mean_clean[1]),
            "clean": clean,
        }
