"""A scalar random-walk Kalman filter, as the paper's code uses on the measured forces.

Model (Fan et al. 2020 §2.3; Kalman 1960): the true value follows a random walk
``x_k = x_{k-1} + w``, ``w ~ N(0, Q)``, and is measured as ``z_k = x_k + v``,
``v ~ N(0, R)``. One step:

    predict:  P- = P + Q
    gain:     K  = P- / (P- + R)
    update:   x  = x + K (z - x),   P = (1 - K) P-

The published code filters each force channel with this model, sharing one variance (so
one gain) between them: Q = 0.25, R = 11, x0 = 0, P0 = 1, reset every episode. Its gain
tends to ``K* = M / (M + R)``, ``M = (Q + sqrt(Q^2 + 4 Q R)) / 2`` (0.1398 for those
constants), see :func:`steady_gain`.
"""

from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp

from jaxflow import paper


class KalmanParams(NamedTuple):
    """Traced constants (vmappable). ``enabled = 0`` passes the measurement through."""

    q: float = paper.KALMAN_Q
    r: float = paper.KALMAN_R
    x0: float = paper.KALMAN_X0
    p0: float = paper.KALMAN_P0
    enabled: float = 1.0
    # 1: the estimate starts at the episode's first measurement instead of x0 (the
    # published code's x0 = 0 makes the filter lag from zero at every episode start)
    from_first: float = 0.0


class KalmanState(NamedTuple):
    x: jnp.ndarray  # (n_channels,) estimates
    p: jnp.ndarray  # scalar variance shared by the channels


def init(
    params: KalmanParams, n_channels: int = 2, dtype=jnp.float32, first=None
) -> KalmanState:
    """A fresh filter (start of an episode): the estimate at ``x0``, or at the first
    measurement ``first`` where ``params.from_first`` is 1."""
    x = jnp.full((n_channels,), params.x0, dtype)
    if first is not None:
        x = jnp.where(jnp.asarray(params.from_first) > 0, jnp.asarray(first, dtype), x)
    return KalmanState(x=x, p=jnp.asarray(params.p0, dtype))


def update(state: KalmanState, z, params: KalmanParams):
    """Fold in one measurement ``z``; returns ``(state, output)``.

    ``output`` is the estimate, or ``z`` itself when ``params.enabled`` is 0.
    """
    z = jnp.asarray(z, state.x.dtype)
    prior = state.p + params.q
    gain = prior / (prior + params.r)
    x = state.x + gain * (z - state.x)
    new = KalmanState(x=x, p=(1 - gain) * prior)
    out = jnp.where(jnp.asarray(params.enabled) > 0, x, z)
    return new, out


def steady_gain(q: float = paper.KALMAN_Q, r: float = paper.KALMAN_R) -> float:
    """The gain the filter converges to (the positive root of the Riccati equation)."""
    m = 0.5 * (q + (q * q + 4 * q * r) ** 0.5)
    return m / (m + r)
