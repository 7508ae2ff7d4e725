"""Known answers and measured orders of accuracy of the spatial operators."""

import jax.numpy as jnp
import numpy as np
import pytest

from jaxflow.advection import quick
from jaxflow.grid import Grid
from jaxflow.operators import (
    divergence,
    laplacian_neumann,
    laplacian_u,
    pad_u,
    vorticity,
)

SIZES = [16, 32, 64, 128]


def slope(hs, errors):
    """Least-squares slope of log(error) against log(h): the measured order."""
    return float(np.polyfit(np.log(hs), np.log(errors), 1)[0])


def interior(x, y):
    return (x > 1.0) & (x < 5.3) & (y > 1.0) & (y < 5.3)


def fields(g):
    xu, yu = g.u_points()
    xv, yv = g.v_points()
    u = 1 + 0.5 * np.sin(xu) * np.cos(yu)
    v = 0.3 * np.cos(xv) * np.sin(yv)
    return (xu, yu, u), (xv, yv, v)


def measured_order(error_on, period=2 * np.pi):
    """Slope of log(max error) against log(h) over the grids of ``SIZES``."""
    grids = [Grid(n, n, period / n) for n in SIZES]
    return slope([g.h for g in grids], [error_on(g) for g in grids])


def test_divergence_order(x64):
    def error(g):
        (_, _, u), (_, _, v) = fields(g)
        x, y = g.centres()
        exact = 0.5 * np.cos(x) * np.cos(y) + 0.3 * np.cos(x) * np.cos(y)
        div = np.asarray(divergence(jnp.asarray(u), jnp.asarray(v), g.h))
        return np.abs(div - exact).max()

    assert measured_order(error) >= 1.8


def test_laplacian_order(x64):
    def error(g):
        (x, y, u), _ = fields(g)
        lap = np.asarray(laplacian_u(pad_u(jnp.asarray(u)), g.h))
        m = interior(x, y)
        return np.abs(lap[m] - (-2 * 0.5 * np.sin(x) * np.cos(y))[m]).max()

    assert measured_order(error) >= 1.8


def test_neumann_laplacian_order(x64):
    def error(g):
        x, y = g.centres()
        p = np.cos(x) * np.cos(2 * y)  # zero normal gradient on the walls
        lap = np.asarray(laplacian_neumann(jnp.asarray(p), g.h))
        return np.abs(lap + 5 * p).max()

    assert measured_order(error, period=np.pi) >= 1.8


def test_vorticity_order(x64):
    def error(g):
        (_, _, u), (_, _, v) = fields(g)
        x, y = g.nodes()
        exact = -0.3 * np.sin(x) * np.sin(y) + 0.5 * np.sin(x) * np.sin(y)
        w = np.asarray(vorticity(jnp.asarray(u), jnp.asarray(v), g.h))
        m = interior(x, y)
        return np.abs(w[m] - exact[m]).max()

    assert measured_order(error) >= 1.8


def convection_errors(u_of, v_of, exact_of, limit):
    errs, hs = [], []
    for n in SIZES:
        g = Grid(n, n, 2 * np.pi / n)
        xu, yu = g.u_points()
        xv, yv = g.v_points()
        cu, _ = quick(
            jnp.asarray(u_of(xu, yu)), jnp.asarray(v_of(xv, yv)), g.h, limit=limit
        )
        m = interior(xu, yu)
        errs.append(np.abs(np.asarray(cu)[m] - exact_of(xu, yu)[m]).max())
        hs.append(g.h)
    return hs, errs


def test_unlimited_quick_convection_order(x64):
    def u_of(x, y):
        return 1 + 0.5 * np.sin(x) * np.cos(y)

    def v_of(x, y):
        return 0.3 * np.cos(x) * np.sin(y)

    def exact(x, y):
        u, v = u_of(x, y), v_of(x, y)
        ux, uy = 0.5 * np.cos(x) * np.cos(y), -0.5 * np.sin(x) * np.sin(y)
        vy = 0.3 * np.cos(x) * np.cos(y)
        return -(2 * u * ux + v * uy + u * vy)

    assert slope(*convection_errors(u_of, v_of, exact, limit=False)) >= 1.8


@pytest.mark.parametrize("limit", [True, False])
def test_quick_convection_order_on_monotone_field(x64, limit):
    # Where the field has no extremum the TVD bound is inactive: second order both ways.
    def u_of(x, y):
        return np.exp(0.2 * x) + 0.1 * y

    def v_of(x, y):
        return 0.2 + 0.0 * x

    def exact(x, y):
        return -(2 * u_of(x, y) * 0.2 * np.exp(0.2 * x) + 0.2 * 0.1)

    assert slope(*convection_errors(u_of, v_of, exact, limit)) >= 1.8


def test_limited_quick_is_bounded():
    # A step advected by the limited scheme creates no new extremum; QUICK alone does.
    from jaxflow.advection import bounded_face_value

    w = jnp.array([0.0, 0.0, 1.0])
    c = jnp.array([0.0, 1.0, 1.0])
    d = jnp.array([1.0, 1.0, 1.0])
    q = bounded_face_value(w, c, d)
    assert float(q.min()) >= 0.0 and float(q.max()) <= 1.0
    assert float(bounded_face_value(w, c, d, limit=False)[1]) > 1.0
