"""Force coefficients, Strouhal number and wake measures (vorticity: ``operators``).

Coefficients use the main cylinder's diameter for every body, as in Fan et al.
(2020): ``Cd = F_x / (1/2 rho U^2 D)``, ``Cl = F_y / (1/2 rho U^2 D)``; forces from the
solver are already per unit span in units of ``rho U^2 D``.
"""

from __future__ import annotations

import numpy as np


def coefficients(forces):
    """``(cd, cl)`` from forces ``(..., n_bodies, 2)``, each ``(..., n_bodies)``."""
    f = np.asarray(forces)
    return 2.0 * f[..., 0], 2.0 * f[..., 1]


def strouhal(signal, dt: float, min_periods: float = 2.0) -> float:
    """Dominant frequency ``f D / U`` of a lift history sampled every ``dt``.

    The peak of the Hann-windowed periodogram, refined by a parabola through the log
    power of the three bins around it. Returns NaN when the record holds fewer than
    ``min_periods`` periods of the peak or the signal is constant.
    """
    x = np.asarray(signal, dtype=float)
    x = x - x.mean()
    n = x.size
    if n < 8 or not np.any(np.abs(x) > 1e-12 * (1 + np.abs(signal).max())):
        return float("nan")
    n_fft = 8 * n  # zero padding: a finer frequency grid for the refinement
    power = np.abs(np.fft.rfft(x * np.hanning(n), n_fft)) ** 2
    power[0] = 0.0
    k = int(np.argmax(power))
    if 0 < k < power.size - 1:
        a, b, c = np.log(power[k - 1 : k + 2] + 1e-300)
        denom = a - 2 * b + c
        k = k + (0.5 * (a - c) / denom if denom != 0 else 0.0)
    f = k / (n_fft * dt)
    if f * n * dt < min_periods:
        return float("nan")
    return float(f)


def amplitude(signal) -> float:
    """Half the peak-to-peak range of a signal."""
    x = np.asarray(signal)
    return float(0.5 * (x.max() - x.min()))


def recirculation_length(u, grid, body) -> float:
    """Length of the closed wake behind ``body`` along its centre line, in D.

    Measured from the rear of the cylinder to the first point where the centre-line
    streamwise velocity turns from negative back to positive (linear interpolation).
    For a steady wake (e.g. Re 40).
    """
    u = np.asarray(u)
    x, y = grid.u_points()
    j = int(np.argmin(np.abs(y[0] - body.y)))
    # average the two rows around the centre line if it falls on a face boundary
    row = u[:, j]
    if abs(y[0, j] - body.y) > 1e-9:
        j2 = j + (1 if y[0, j] < body.y else -1)
        row = 0.5 * (u[:, j] + u[:, j2])
    xs = x[:, 0]
    behind = xs > body.x + body.r
    xs, row = xs[behind], row[behind]
    neg = np.nonzero(row < 0)[0]
    if neg.size == 0:
        return 0.0
    after = np.nonzero(row[neg[0] :] >= 0)[0]
    if after.size == 0:
        return float("nan")  # still reversed at the outlet
    k = neg[0] + after[0]  # first point downstream with forward flow again
    x0 = xs[k - 1] + (xs[k] - xs[k - 1]) * (-row[k - 1]) / (row[k] - row[k - 1])
    return float(x0 - (body.x + body.r))


def summarise(cd, cl, dt: float, names) -> dict:
    """Per body: mean Cd, mean Cl, Cl amplitude and Strouhal number of histories.

    With several bodies, ``"all"`` is the same for the sum of their coefficients (all
    on the main cylinder's D): the force on the whole system, where the momentum that
    the spinning cylinders put in shows up (a net thrust needs a momentum source).
    """
    if len(names) > 1:
        if "all" in names:
            raise ValueError("a body may not be named 'all' (the bodies' sum)")
        cd = np.concatenate([cd, cd.sum(axis=1, keepdims=True)], axis=1)
        cl = np.concatenate([cl, cl.sum(axis=1, keepdims=True)], axis=1)
        names = [*names, "all"]
    out = {}
    for k, name in enumerate(names):
        out[name] = {
            "cd_mean": float(np.mean(cd[:, k])),
            "cd_std": float(np.std(cd[:, k])),
            "cl_mean": float(np.mean(cl[:, k])),
            "cl_std": float(np.std(cl[:, k])),
            "cl_amplitude": amplitude(cl[:, k]),
            "strouhal": strouhal(cl[:, k], dt),
        }
    return out


def observed_order(h, f) -> float:
    """Observed order of convergence ``p`` from three grids of any refinement ratios.

    With ``f(h) = f0 + C h^p`` and ``h1 > h2 > h3``, ``(f2 - f1) / (f3 - f2) = r32^p
    (r21^p - 1) / (r32^p - 1)``, ``r21 = h1 / h2``, ``r32 = h2 / h3`` (Roache 1998,
    §5.4; Celik et al. 2008, eq. 3 for unequal ratios), solved for ``p`` by bisection
    on [0.05, 10]. NaN where the three values do not converge monotonically (the
    differences change sign, or the ratio falls outside that range of ``p``).
    """
    (h1, h2, h3), (f1, f2, f3) = np.asarray(h, float), np.asarray(f, float)
    if not h1 > h2 > h3 > 0:
        raise ValueError(f"need h1 > h2 > h3 > 0, got {h1}, {h2}, {h3}")
    d21, d32 = f2 - f1, f3 - f2
    if d32 == 0 or d21 * d32 <= 0:
        return float("nan")
    target = d21 / d32
    r21, r32 = h1 / h2, h2 / h3

    def ratio(p):
        return r32**p * (r21**p - 1) / (r32**p - 1)

    lo, hi = 0.05, 10.0
    if not ratio(lo) <= target <= ratio(hi):
        return float("nan")
    for _ in range(80):  # ratio(p) grows with p
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if ratio(mid) < target else (lo, mid)
    return 0.5 * (lo + hi)


def richardson(h, f, p: float) -> float:
    """Richardson's estimate of ``f`` at ``h = 0`` from the two finest of ``(h, f)``:
    ``f_fine + (f_fine - f_coarse) / ((h_coarse / h_fine)^p - 1)``."""
    h = np.asarray(h, float)
    f = np.asarray(f, float)
    order = np.argsort(h)
    (hf, hc), (ff, fc) = h[order[:2]], f[order[:2]]
    return float(ff + (ff - fc) / ((hc / hf) ** p - 1))


def extrapolate(h, f) -> tuple[float, float | None]:
    """``(order, estimate at h = 0)`` from three grids: :func:`observed_order`, then
    :func:`richardson` with it; the estimate is None where the order is NaN (no
    monotone convergence, so no extrapolation is defensible)."""
    p = observed_order(h, f)
    return p, (richardson(h, f, p) if np.isfinite(p) else None)
