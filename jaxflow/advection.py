"""Convective fluxes: QUICK with a TVD bound.

The face value is Leonard's (1979) QUICK interpolation, the kappa = 1/2 member of the
upwind-biased kappa family (van Leer 1985),

    q_f = c + (1 + kappa)/4 (d - c) + (1 - kappa)/4 (c - w),

with ``w, c, d`` the far-upwind, upwind and downwind values. It is then bounded in
Leonard's normalised-variable form by the TVD region (Sweby 1984): q_f lies between
``c``
and ``median(c, d, 2c - w)``, which falls back to first-order upwinding at extrema.
Lily-Pad,
the solver of Fan et al. (2020), uses the kappa = 1/3 member with a similar median
limiter;
``kappa`` is a parameter.

The momentum equation is written in conservative form, ``d(u_i)/dt = -d(u_j u_i)/dx_j``;
fluxes live on the faces of each velocity component's control volume.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp

from jaxflow.operators import pad_u, pad_v


def bounded_face_value(w, c, d, kappa=0.5, limit=True):
    """QUICK face value from (far-upwind, upwind, downwind), kept inside the TVD region.

    With ``D = d - c`` and ``E = c - w`` the bound reads ``q = c + minmod(x, D, E)``,
    ``x = (1 + kappa)/4 D + (1 - kappa)/4 E`` the QUICK increment: the increment is cut
    to the smaller of the two slopes, and to zero at an extremum (``D E <= 0``). Like
    every TVD scheme it is first order at smooth extrema; ``limit=False`` gives the
    plain (second-order, unbounded) kappa scheme.
    """
    down = d - c
    up = c - w
    x = 0.25 * (1 + kappa) * down + 0.25 * (1 - kappa) * up
    if not limit:
        return c + x
    lo = jnp.minimum(jnp.maximum(down, up), 0.0)
    hi = jnp.maximum(jnp.minimum(down, up), 0.0)
    return c + jnp.minimum(jnp.maximum(x, lo), hi)


def upwind_flux(vel, m2, m1, p1, p2, kappa=0.5, limit=True):
    """Flux ``vel * q`` through a face between the values ``m1`` (behind) and ``p1``.

    ``m2`` and ``p2`` are the next values out on each side; the upwind side is picked by
    the sign of the advecting velocity ``vel`` before the (costly) limiter, so it runs
    once per face.
    """
    pos = vel > 0
    w = jnp.where(pos, m2, p2)
    c = jnp.where(pos, m1, p1)
    d = jnp.where(pos, p1, m1)
    return vel * bounded_face_value(w, c, d, kappa, limit)


def padded(u, v):
    """``(pad_u(u), pad_v(v))``, built once and kept whole.

    The barrier keeps XLA from fusing each pad into every stencil that reads it: left
    to itself it materialises several shifted copies of each field per call, which
    cost a third of the advection's time and as much again in the diffusion
    (BENCHMARKS.md, the step's breakdown). The values are the same either way.
    Shapes ``(nx + 3, ny + 2)`` and ``(nx + 4, ny + 3)``.
    """
    return jax.lax.optimization_barrier((pad_u(u), pad_v(v)))


def quick(u, v, h, kappa=0.5, limit=True, pads=None):
    """Convective tendencies ``(-div(u u), -div(u v))`` at every x-face and y-face.

    Rows of the result that lie on the domain boundary are not meaningful (the boundary
    values are set by the boundary conditions) and hold zeros where a wall has no flux.
    Shapes: ``(nx + 1, ny)`` and ``(nx, ny + 1)``. ``pads``: :func:`padded` of
    ``(u, v)`` where the caller has it already (the right-hand side shares it with the
    diffusion).
    """
    flux = functools.partial(upwind_flux, kappa=kappa, limit=limit)
    up, vp = padded(u, v) if pads is None else pads
    nx = v.shape[0]

    # x-momentum. Flux in x at the cell centres (between faces i and i+1), i = 0..nx-1.
    ur = up[:, 1:-1]
    adv = 0.5 * (u[1:] + u[:-1])
    fx = flux(adv, ur[:-3], ur[1:-2], ur[2:-1], ur[3:])
    # Flux in y at interior corners (interior x-faces i = 1..nx-1, y = j h, j =
    # 1..ny-1);
    # the walls carry none (v = 0 there).
    adv = 0.5 * (v[1:, 1:-1] + v[:-1, 1:-1])
    uc = up[2:-2]  # interior faces, with y-ghosts
    fy = flux(adv, uc[:, :-3], uc[:, 1:-2], uc[:, 2:-1], uc[:, 3:])
    fy = jnp.pad(fy, ((0, 0), (1, 1)))
    cu = -(fx[1:] - fx[:-1]) / h - (fy[:, 1:] - fy[:, :-1]) / h
    cu = jnp.pad(cu, ((1, 1), (0, 0)))

    # y-momentum. Flux in y at the cell centres, j = 0..ny-1.
    vc = vp[2:-2]
    adv = 0.5 * (v[:, 1:] + v[:, :-1])
    gy = flux(adv, vc[:, :-3], vc[:, 1:-2], vc[:, 2:-1], vc[:, 3:])
    # Flux in x at the corners of the interior y-faces: x = i h, i = 0..nx (the inlet
    # and
    # outlet corners included, through the ghosts), y = j h, j = 1..ny-1.
    adv = 0.5 * (u[:, 1:] + u[:, :-1])
    vr = vp[:, 2:-2]
    gx = flux(adv, vr[: nx + 1], vr[1 : nx + 2], vr[2 : nx + 3], vr[3 : nx + 4])
    cv = -(gx[1:] - gx[:-1]) / h - (gy[:, 1:] - gy[:, :-1]) / h
    cv = jnp.pad(cv, ((0, 0), (1, 1)))
    return cu, cv
