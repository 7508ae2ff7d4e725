"""Finite differences on the staggered grid (second order, see ``grid.py``).

Boundary conditions of the paper's solver (Lily-Pad, Weymouth & Yue 2011; Fan et al.
2020 §2): uniform inflow ``u = U, v = 0`` at x = 0; slip walls ``v = 0, du/dy = 0`` at y
= 0 and y = H; at x = L the outflow face is set by the convective exit condition in
``solver.py`` and the tangential velocity has zero gradient. They enter through the
ghost values built by :func:`pad_u` and :func:`pad_v`; the stored arrays hold no ghosts.
"""

from __future__ import annotations

import jax.numpy as jnp


def pad_u(u):
    """``u`` with one ghost face/row on every side: shape ``(nx + 3, ny + 2)``.

    In x the boundary faces are real unknowns, and the ghosts beyond them copy them
    (uniform inflow, zero-gradient outflow); in y the slip walls mirror ``u`` evenly.
    """
    u = jnp.concatenate([u[:1], u, u[-1:]], axis=0)
    return jnp.concatenate([u[:, :1], u, u[:, -1:]], axis=1)


def pad_v(v):
    """``v`` with two ghost columns in x and one ghost face in y: ``(nx + 4, ny + 3)``.

    At the inlet ``v = 0`` on the face x = 0, so the ghosts are the odd mirror; at the
    outlet they copy the last column (zero gradient); at the slip walls ``v`` is odd
    about the wall face.
    """
    v = jnp.concatenate([-v[1::-1], v, v[-1:], v[-1:]], axis=0)
    return jnp.concatenate([-v[:, 1:2], v, -v[:, -2:-1]], axis=1)


def divergence(u, v, h):
    """Cell-centred ``du/dx + dv/dy`` (shape ``(nx, ny)``)."""
    return (u[1:] - u[:-1] + v[:, 1:] - v[:, :-1]) / h


def laplacian_u(up, h):
    """Five-point Laplacian of ``u`` at every x-face, from the padded field."""
    c = up[1:-1, 1:-1]
    return (up[2:, 1:-1] + up[:-2, 1:-1] + up[1:-1, 2:] + up[1:-1, :-2] - 4 * c) / h**2


def laplacian_v(vp, h):
    """Five-point Laplacian of ``v`` at every y-face, from the padded field."""
    c = vp[2:-2, 1:-1]
    return (
        vp[3:-1, 1:-1] + vp[1:-3, 1:-1] + vp[2:-2, 2:] + vp[2:-2, :-2] - 4 * c
    ) / h**2


def laplacian_neumann(p, h):
    """Five-point Laplacian of a cell-centred field with zero normal gradient on all
    sides.

    This is the operator the pressure solve inverts (``pressure.py``).
    """
    q = jnp.pad(p, 1, mode="edge")
    return (q[2:, 1:-1] + q[:-2, 1:-1] + q[1:-1, 2:] + q[1:-1, :-2] - 4 * p) / h**2


def subtract_gradient(u, v, phi, h):
    """``(u, v) - grad(phi)`` on the interior faces; boundary faces are left
    unchanged."""
    u = u.at[1:-1].add(-(phi[1:] - phi[:-1]) / h)
    v = v.at[:, 1:-1].add(-(phi[:, 1:] - phi[:, :-1]) / h)
    return u, v


def vorticity(u, v, h):
    """``dv/dx - du/dy`` at the cell corners, shape ``(nx + 1, ny + 1)``.

    Ghost values give the boundary corners: zero normal gradient of ``v`` at the
    outflow,
    ``v = 0`` at the inlet, and zero vorticity on the slip walls.
    """
    vp = pad_v(v)[1:-1, 1:-1]  # one ghost column each side in x
    up = pad_u(u)[1:-1]  # one ghost row each side in y
    dvdx = (vp[1:] - vp[:-1]) / h
    dudy = (up[:, 1:] - up[:, :-1]) / h
    return dvdx - dudy


def centre_velocity(u, v):
    """Velocity interpolated to the cell centres (two arrays of shape ``(nx, ny)``)."""
    return 0.5 * (u[1:] + u[:-1]), 0.5 * (v[:, 1:] + v[:, :-1])
