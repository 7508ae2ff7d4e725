"""Pressure Poisson solve by fast transforms, and the projection.

With the normal velocity given on every boundary (inflow, outflow after the flux
correction, slip walls) the projection's potential has zero normal gradient on all four
sides, so the five-point Neumann Laplacian is diagonalised by the 2-D DCT-II (its
eigenvalues are ``(2 cos(pi k1 / nx) - 2 + 2 cos(pi k2 / ny) - 2) / h^2``).

Rather than two real DCTs (``jax.scipy.fft.dctn``, measured 2.3-4.5 ms at 384 x 192 on 2
cores), the solve uses Makhoul's (1980) mapping of the DCT-II onto a same-size real FFT
of the even/odd-reordered input. In the FFT domain, "DCT, divide by the eigenvalue,
inverse DCT" is an elementwise real-linear map of each half-spectrum coefficient ``a =
V[k1, k2]`` and its mirror ``b = V[-k1, k2]``:

    V'[k1, k2] = g * (Re(A a + B b) - i Re(C a + D b)),

with ``A, B, C, D, g`` precomputed. The cost is one ``rfft2`` and one ``irfft2``, the
same as a bare periodic solve.
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from jaxflow.operators import divergence, subtract_gradient


def reorder(x):
    """Makhoul's permutation on both axes (even sizes): even samples ascending, then
    odd ones descending, along each axis.

    Written as one block of the four (even, odd) x (even, odd) strided quarters, so
    XLA builds it in one pass over memory (the same permutation taken axis by axis
    costs four kernels; ``python -m experiments.benchmark breakdown``).
    """
    ee = x[0::2, 0::2]
    eo = x[0::2, 1::2][:, ::-1]
    oe = x[1::2, 0::2][::-1]
    oo = x[1::2, 1::2][::-1, ::-1]
    return jnp.concatenate(
        [jnp.concatenate([ee, eo], 1), jnp.concatenate([oe, oo], 1)], 0
    )


def unorder(y):
    """The inverse of :func:`reorder`: interleave each axis's first half with its
    reversed second half."""
    n1, n2 = y.shape
    m1, m2 = n1 // 2, n2 // 2
    a = y[:m1, :m2]  # even rows, even columns
    b = y[:m1, m2:][:, ::-1]  # even rows, odd columns
    c = y[m1:, :m2][::-1]
    d = y[m1:, m2:][::-1, ::-1]
    even = jnp.stack([a, b], -1).reshape(m1, n2)
    odd = jnp.stack([c, d], -1).reshape(m1, n2)
    return jnp.stack([even, odd], 1).reshape(n1, n2)


def spectral_map(coeffs, a):
    """ "DCT, divide by the eigenvalue, inverse DCT" on the half-spectrum ``a`` of the
    reordered right-hand side (Makhoul 1980; the module docstring)."""
    big_a, big_b, big_c, big_d, g = coeffs
    # V[-k1, k2]: row 0 stays, the others reversed (the same as rolling the flip).
    b = jnp.concatenate([a[:1], a[1:][::-1]], 0)
    return g * (jnp.real(big_a * a + big_b * b) - 1j * jnp.real(big_c * a + big_d * b))


def neumann_coefficients(n1, n2, h, dtype):
    """The five complex arrays :func:`spectral_map` takes for an ``n1 x n2`` grid of
    spacing ``h``: Makhoul's 2-D DCT twiddles times the Neumann Laplacian's inverse
    eigenvalues (the constant mode set to zero)."""
    m = n2 // 2 + 1
    k1 = np.arange(n1)[:, None]
    k2 = np.arange(m)[None, :]
    p = np.exp(-1j * np.pi * k1 / (2 * n1))
    q = np.exp(-1j * np.pi * k2 / (2 * n2))
    # The DCT twiddles at the mirrored indices: W[N - k] = -i conj(W[k]).
    r1 = -1j * np.conj(p)
    r2 = -1j * np.conj(q)

    def inverse_eigenvalue(a, b):
        lam = (2 * np.cos(np.pi * a / n1) - 2 + 2 * np.cos(np.pi * b / n2) - 2) / h**2
        safe = np.where(np.abs(lam) < 1e-30, 1.0, lam)
        # The constant mode is the solve's free constant: set it to zero.
        return np.where(np.abs(lam) < 1e-30, 0.0, 1.0 / safe)

    has1 = k1 > 0
    has2 = k2 > 0
    i1 = inverse_eigenvalue(k1, k2)
    i2 = inverse_eigenvalue(n1 - k1, k2) * has1
    i3 = inverse_eigenvalue(k1, n2 - k2) * has2
    i4 = inverse_eigenvalue(n1 - k1, n2 - k2) * has1 * has2
    # Each DCT coefficient X[+-k1, +-k2] is Re(alpha a + beta b) (Makhoul's 2-D
    # formula).
    a1, b1 = 0.5 * p * q * i1, 0.5 * np.conj(p) * q * i1
    a2, b2 = 0.5 * np.conj(r1) * q * i2, 0.5 * r1 * q * i2
    a3, b3 = 0.5 * p * np.conj(r2) * i3, 0.5 * np.conj(p) * np.conj(r2) * i3
    a4, b4 = 0.5 * np.conj(r1 * r2) * i4, 0.5 * r1 * np.conj(r2) * i4
    g = np.conj(p * q)
    cdtype = np.complex128 if np.dtype(dtype) == np.float64 else np.complex64
    return tuple(
        jnp.asarray(c.astype(cdtype)) for c in (a1 - a4, b1 - b4, a2 + a3, b2 + b3, g)
    )


def make_neumann_solver(nx: int, ny: int, h: float, dtype=jnp.float32):
    """``solve(rhs) -> phi`` with ``laplacian_neumann(phi) = rhs - mean(rhs)``, zero
    mean.

    ``nx`` and ``ny`` must be even (the reordering pairs samples).
    """
    if nx % 2 or ny % 2:
        raise ValueError(f"the fast Neumann solve needs even nx, ny; got {nx} x {ny}")
    coeffs = neumann_coefficients(nx, ny, h, dtype)

    def solve(rhs):
        spec = spectral_map(coeffs, jnp.fft.rfft2(reorder(rhs)))
        return unorder(jnp.fft.irfft2(spec, s=(nx, ny))).astype(rhs.dtype)

    return solve


def project(u, v, h, solve):
    """Chorin's projection: remove the gradient part of ``(u, v)``; returns ``(u, v,
    phi)``.

    ``phi`` solves ``lap(phi) = div(u, v)`` with zero normal gradient, so the boundary
    normal velocities are kept and the result is discretely divergence-free.
    """
    u, v = jnp.asarray(u), jnp.asarray(v)
    phi = solve(divergence(u, v, h))
    u, v = subtract_gradient(u, v, phi, h)
    return u, v, phi
