"""The force on the bodies from a momentum balance on a control volume (CV).

Integral momentum balance for the fluid in a fixed volume V with surface S and outward
normal n (e.g. Batchelor 1967, §3.2; Noca, Shiels & Jeon 1999, eq. 2): the force of the
fluid on whatever lies inside V, per unit span and density, is

    F = -d/dt int_V u dV - oint_S [ u (u . n) + p n - nu (grad u + grad u^T) . n ] ds.

With Brinkman penalisation the bodies' interiors are fluid too (driven to the rigid
motion by the penalisation term), so V holds fluid only, ``int_V u dV`` includes the
penalised cells, and F is the reaction of the penalisation term inside V: the sum of
``Forces.total`` (``brinkman.py``) over the bodies V encloses. The surface integral
only reads the flow away from the bodies, so it is an independent measurement of that
force: it does not use the masks, the penalisation step or the solver's QUICK fluxes.

Discretisation, on the staggered grid of ``grid.py`` (second order): the CV edges lie
on cell faces, ``x = i0 h, i1 h`` and ``y = j0 h, j1 h``. ``int u dV`` is the trapezoid
rule over the x-faces (half weight on the two edge columns), ``int v dV`` the same over
the y-faces. On a vertical edge the quantities sit at the x-face centres ``(i h, (j +
1/2) h)``: ``u`` is stored there, ``v`` is the mean of its four neighbours, ``p`` the
mean of the two cell centres beside the face, ``du/dx`` the central difference across
the face, and the shear ``du/dy + dv/dx`` the mean of its values at the face's two
corners; horizontal edges are the same with x and y swapped. Each edge integral is the
midpoint rule. The pressure and the Laplacian part of the viscous term are then exactly
the telescoped sums of the solver's gradient and five-point Laplacian over the CV; the
convective flux differs from the solver's (upwind-biased, limited) one at O(h^2).

Time: over a rollout from ``t0`` to ``t0 + T`` the storage term is ``(int u dV(T) - int
u dV(0)) / T`` and the surface terms are averaged over the steps, each step's velocity
terms as the mean of its start and end (the trapezoid of Heun's stages) and its
pressure term with the step's pressure ``FlowState.p`` (``p / rho`` with ``du/dt = ...
- grad p``, the potential the step's projections removed, see ``solver.py``).
"""

from __future__ import annotations

import dataclasses
import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from jaxflow.config import FlowConfig
from jaxflow.solver import Forces, make_step

#: Cells between a CV edge and the outer edge of any body's smoothing band: the edge
#: stencils reach one cell across the edge, and must see no mask.
CLEARANCE_CELLS = 2


@dataclasses.dataclass(frozen=True)
class ControlVolume:
    """A rectangle ``[i0 h, i1 h] x [j0 h, j1 h]`` whose edges lie on cell faces.

    ``inside`` holds the indices of the bodies it encloses (in ``config.bodies``). Build
    it with :func:`control_volume` or :func:`around_bodies`, which check it.
    """

    i0: int
    i1: int
    j0: int
    j1: int
    h: float
    inside: tuple[int, ...]

    @property
    def bounds(self) -> tuple[float, float, float, float]:
        """``(x0, x1, y0, y1)`` in D."""
        return (self.i0 * self.h, self.i1 * self.h, self.j0 * self.h, self.j1 * self.h)


def _distance_to_boundary(x, y, x0, x1, y0, y1) -> float:
    """Distance from the point ``(x, y)`` to the boundary of the rectangle."""
    if x0 <= x <= x1 and y0 <= y <= y1:
        return min(x - x0, x1 - x, y - y0, y1 - y)
    return math.hypot(max(x0 - x, 0.0, x - x1), max(y0 - y, 0.0, y - y1))


def control_volume(
    config: FlowConfig, x0: float, x1: float, y0: float, y1: float
) -> ControlVolume:
    """The CV ``[x0, x1] x [y0, y1]`` (in D), widened to the enclosing cell faces.

    Raises ValueError unless its edges lie at least one cell inside the domain and at
    least ``CLEARANCE_CELLS`` cells clear of every body's smoothing band.
    """
    bounds = (x0, x1, y0, y1)
    if not all(
        isinstance(b, (int, float, np.number)) and math.isfinite(b) for b in bounds
    ):
        raise ValueError(f"the control volume's bounds must be finite, got {bounds}")
    if not (x0 < x1 and y0 < y1):
        raise ValueError(f"the control volume needs x0 < x1 and y0 < y1, got {bounds}")
    grid, h = config.grid, config.h
    i0 = math.floor(x0 / h + 1e-9)
    i1 = math.ceil(x1 / h - 1e-9)
    j0 = math.floor(y0 / h + 1e-9)
    j1 = math.ceil(y1 / h - 1e-9)
    if not (1 <= i0 and i1 <= grid.nx - 1 and 1 <= j0 and j1 <= grid.ny - 1):
        raise ValueError(
            f"the control volume [{i0 * h:g}, {i1 * h:g}] x [{j0 * h:g}, {j1 * h:g}] "
            f"does not lie inside the {config.length:g} x {config.height:g} domain "
            f"with one cell ({h:g} D) to spare on each side"
        )
    xa, xb, ya, yb = i0 * h, i1 * h, j0 * h, j1 * h
    need = config.width + CLEARANCE_CELLS * h
    inside = []
    for k, b in enumerate(config.bodies):
        clear = _distance_to_boundary(b.x, b.y, xa, xb, ya, yb) - b.r
        if clear < need:
            raise ValueError(
                f"the control volume [{xa:g}, {xb:g}] x [{ya:g}, {yb:g}] passes "
                f"{clear:.4g} D from the surface of body {b.name!r}; its edges must "
                f"stay {need:.4g} D clear (the {config.width:g} D smoothing band and "
                f"{CLEARANCE_CELLS} cells)"
            )
        if xa < b.x < xb and ya < b.y < yb:
            inside.append(k)
    return ControlVolume(i0, i1, j0, j1, h, tuple(inside))


def around_bodies(config: FlowConfig, margin: float, bodies=None) -> ControlVolume:
    """The CV of the bodies' bounding box grown by ``margin`` (D) on every side.

    ``bodies`` picks indices into ``config.bodies`` (default: all of them).
    """
    if not (isinstance(margin, (int, float, np.number)) and math.isfinite(margin)):
        raise ValueError(f"margin must be a finite number, got {margin!r}")
    picked = range(len(config.bodies)) if bodies is None else bodies
    chosen = [config.bodies[k] for k in picked]
    if not chosen:
        raise ValueError("around_bodies needs at least one body")
    return control_volume(
        config,
        min(b.x - b.r for b in chosen) - margin,
        max(b.x + b.r for b in chosen) + margin,
        min(b.y - b.r for b in chosen) - margin,
        max(b.y + b.r for b in chosen) + margin,
    )


def cv_momentum(cv: ControlVolume, u, v):
    """``int_CV (u, v) dV`` by the trapezoid rule over the faces: shape ``(2,)``."""
    uu = u[cv.i0 : cv.i1 + 1, cv.j0 : cv.j1]
    vv = v[cv.i0 : cv.i1, cv.j0 : cv.j1 + 1]
    mx = uu.sum() - 0.5 * (uu[0].sum() + uu[-1].sum())
    my = vv.sum() - 0.5 * (vv[:, 0].sum() + vv[:, -1].sum())
    return jnp.stack([mx, my]) * cv.h**2


def _vertical_edge(cv, u, v, nu, i):
    """Momentum flux and viscous traction on the edge ``x = i h`` for ``n = +x``."""
    h, j0, j1 = cv.h, cv.j0, cv.j1
    un = u[i, j0:j1]
    vq = v[i - 1 : i + 1, j0 : j1 + 1]
    vt = 0.25 * (vq[0, :-1] + vq[1, :-1] + vq[0, 1:] + vq[1, 1:])
    dudx = (u[i + 1, j0:j1] - u[i - 1, j0:j1]) / (2 * h)
    # shear du/dy + dv/dx at the corners (i h, j h), j = j0 .. j1
    shear = (u[i, j0 : j1 + 1] - u[i, j0 - 1 : j1]) / h + (vq[1] - vq[0]) / h
    shear = 0.5 * (shear[:-1] + shear[1:])
    flux = jnp.stack([jnp.sum(un * un), jnp.sum(vt * un)]) * h
    viscous = nu * jnp.stack([jnp.sum(2 * dudx), jnp.sum(shear)]) * h
    return flux, viscous


def _horizontal_edge(cv, u, v, nu, j):
    """Momentum flux and viscous traction on the edge ``y = j h`` for ``n = +y``."""
    h, i0, i1 = cv.h, cv.i0, cv.i1
    vn = v[i0:i1, j]
    uq = u[i0 : i1 + 1, j - 1 : j + 1]
    ut = 0.25 * (uq[:-1, 0] + uq[1:, 0] + uq[:-1, 1] + uq[1:, 1])
    dvdy = (v[i0:i1, j + 1] - v[i0:i1, j - 1]) / (2 * h)
    # shear at the corners (i h, j h), i = i0 .. i1
    shear = (uq[:, 1] - uq[:, 0]) / h + (v[i0 : i1 + 1, j] - v[i0 - 1 : i1, j]) / h
    shear = 0.5 * (shear[:-1] + shear[1:])
    flux = jnp.stack([jnp.sum(ut * vn), jnp.sum(vn * vn)]) * h
    viscous = nu * jnp.stack([jnp.sum(shear), jnp.sum(2 * dvdy)]) * h
    return flux, viscous


def velocity_terms(cv: ControlVolume, u, v, nu):
    """``(-oint u (u . n) ds, oint nu (grad u + grad u^T) . n ds)``, each ``(2,)``.

    Signed as they enter the force on the CV's contents.
    """
    fr, vr = _vertical_edge(cv, u, v, nu, cv.i1)
    fl, vl = _vertical_edge(cv, u, v, nu, cv.i0)
    ft, vt = _horizontal_edge(cv, u, v, nu, cv.j1)
    fb, vb = _horizontal_edge(cv, u, v, nu, cv.j0)
    return -(fr - fl + ft - fb), vr - vl + vt - vb


def pressure_term(cv: ControlVolume, p):
    """``-oint p n ds``, ``p`` at the cell centres averaged onto the edges: ``(2,)``."""
    i0, i1, j0, j1, h = cv.i0, cv.i1, cv.j0, cv.j1, cv.h
    right = 0.5 * (p[i1 - 1, j0:j1] + p[i1, j0:j1])
    left = 0.5 * (p[i0 - 1, j0:j1] + p[i0, j0:j1])
    top = 0.5 * (p[i0:i1, j1 - 1] + p[i0:i1, j1])
    bottom = 0.5 * (p[i0:i1, j0 - 1] + p[i0:i1, j0])
    return -jnp.stack([jnp.sum(right - left), jnp.sum(top - bottom)]) * h


class BalanceTrace(NamedTuple):
    """Per-step terms of the CV balance over a rollout of ``n`` steps.

    ``momentum`` is ``int_CV u dV`` at the start and after every step, ``(n + 1, 2)``;
    ``flux``, ``pressure`` and ``viscous`` are each step's surface terms as they enter
    the force, ``(n, 2)``; ``forces`` are the solver's per-body forces, ``(n, n_bodies,
    2)``.
    """

    momentum: jnp.ndarray
    flux: jnp.ndarray
    pressure: jnp.ndarray
    viscous: jnp.ndarray
    forces: Forces


def make_balance_rollout(
    config: FlowConfig, n_steps: int, cv: ControlVolume, **numerics
):
    """``rollout(state, rotation) -> (state, BalanceTrace)``: ``n_steps`` solver steps
    at fixed rotation, with the CV's momentum and surface terms at every step.

    One ``lax.scan``; jit the result once. ``numerics`` go to ``solver.make_step``.
    """
    if not (isinstance(n_steps, (int, np.integer)) and n_steps >= 1):
        raise ValueError(f"n_steps must be an integer >= 1, got {n_steps!r}")
    if not isinstance(cv, ControlVolume) or cv.h != config.h:
        raise ValueError("cv must be a ControlVolume built for this config's grid")
    step = make_step(config, **numerics)
    nu = config.nu

    def body(state, rotation):
        new, forces = step(state, rotation)
        flux0, visc0 = velocity_terms(cv, state.u, state.v, nu)
        flux1, visc1 = velocity_terms(cv, new.u, new.v, nu)
        out = (
            cv_momentum(cv, new.u, new.v),
            0.5 * (flux0 + flux1),
            pressure_term(cv, new.p),
            0.5 * (visc0 + visc1),
            forces,
        )
        return new, out

    def rollout(state, rotation):
        m0 = cv_momentum(cv, state.u, state.v)
        state, (m, flux, pres, visc, forces) = jax.lax.scan(
            lambda s, _: body(s, rotation), state, None, length=n_steps
        )
        momentum = jnp.concatenate([m0[None], m], axis=0)
        return state, BalanceTrace(momentum, flux, pres, visc, forces)

    return rollout


def summarise_balance(trace: BalanceTrace, cv: ControlVolume, config: FlowConfig):
    """Time means of the CV force and its terms beside the solver's body forces.

    All forces per unit span in ``rho U^2 D`` (``Cd = 2 F_x``), each a list ``[F_x,
    F_y]``. ``bodies_total`` and ``bodies_pressure`` sum ``Forces.total`` and
    ``Forces.pressure`` over the bodies inside the CV; ``mismatch`` is ``cv_total -
    bodies_total``; ``residual_rms`` is the rms over the steps of the same difference
    step by step (the storage term then from each step's change of momentum).
    """
    tr = jax.tree.map(lambda a: np.asarray(a, dtype=np.float64), jax.device_get(trace))
    n = tr.flux.shape[0]
    duration = n * config.dt
    storage = -(tr.momentum[-1] - tr.momentum[0]) / duration
    flux, pres, visc = tr.flux.mean(0), tr.pressure.mean(0), tr.viscous.mean(0)
    total = storage + flux + pres + visc
    idx = list(cv.inside)
    per_step_bodies = tr.forces.total[:, idx].sum(1)
    bodies_total = tr.forces.total[:, idx].mean(0).sum(0)
    bodies_pressure = tr.forces.pressure[:, idx].mean(0).sum(0)
    per_step = (
        -np.diff(tr.momentum, axis=0) / config.dt + tr.flux + tr.pressure + tr.viscous
    )
    residual = per_step - per_step_bodies
    per_body = {
        config.bodies[k].name: {
            "total": tr.forces.total[:, k].mean(0).tolist(),
            "pressure": tr.forces.pressure[:, k].mean(0).tolist(),
        }
        for k in range(len(config.bodies))
    }
    return {
        "cv": {
            "bounds": list(cv.bounds),
            "bodies": [config.bodies[k].name for k in idx],
        },
        "steps": n,
        "duration": duration,
        "storage": storage.tolist(),
        "flux": flux.tolist(),
        "pressure": pres.tolist(),
        "viscous": visc.tolist(),
        "cv_total": total.tolist(),
        "bodies_total": bodies_total.tolist(),
        "bodies_pressure": bodies_pressure.tolist(),
        "mismatch": (total - bodies_total).tolist(),
        "residual_rms": np.sqrt((residual**2).mean(0)).tolist(),
        "per_body": per_body,
    }


def balance(
    config: FlowConfig, state, rotation, n_steps: int, cv: ControlVolume, **numerics
):
    """Run ``n_steps`` from ``state`` and return ``(state, summary)``.

    ``summary`` is :func:`summarise_balance`'s dict; see there for the keys.
    """
    rollout = jax.jit(make_balance_rollout(config, n_steps, cv, **numerics))
    rotation = jnp.asarray(rotation, state.u.dtype)
    state, trace = rollout(state, rotation)
    return state, summarise_balance(trace, cv, config)
