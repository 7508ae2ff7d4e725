import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxflow.operators import divergence, laplacian_neumann
from jaxflow.pressure import make_neumann_solver, project, reorder, unorder


@pytest.mark.parametrize("shape", [(4, 6), (8, 8), (48, 24), (20, 34)])
def test_neumann_solve_inverts_the_laplacian(x64, shape):
    nx, ny = shape
    h = 0.37
    rng = np.random.default_rng(0)
    rhs = rng.normal(size=shape)
    rhs -= rhs.mean()
    solve = jax.jit(make_neumann_solver(nx, ny, h, jnp.float64))
    phi = solve(jnp.asarray(rhs))
    assert float(jnp.abs(laplacian_neumann(phi, h) - rhs).max()) < 1e-11
    assert abs(float(phi.mean())) < 1e-12


def test_neumann_solve_drops_the_mean_of_an_incompatible_rhs(x64):
    solve = make_neumann_solver(8, 6, 1.0, jnp.float64)
    rhs = np.random.default_rng(1).normal(size=(8, 6))
    phi = solve(jnp.asarray(rhs))
    residual = laplacian_neumann(phi, 1.0) - rhs
    np.testing.assert_allclose(np.asarray(residual), -rhs.mean(), atol=1e-11)


@pytest.mark.parametrize("shape", [(2, 2), (4, 6), (10, 4)])
def test_makhoul_permutation_and_its_inverse(shape):
    # Each axis: the even samples ascending, then the odd ones descending (Makhoul
    # 1980), here written from its definition by index arrays.
    x = np.arange(shape[0] * shape[1], dtype=np.float32).reshape(shape)

    def order(n):
        return np.concatenate([np.arange(0, n, 2), np.arange(n - 1, 0, -2)])

    expected = x[order(shape[0])][:, order(shape[1])]
    np.testing.assert_array_equal(np.asarray(reorder(jnp.asarray(x))), expected)
    np.testing.assert_array_equal(np.asarray(unorder(jnp.asarray(expected))), x)


def test_odd_grid_is_refused():
    with pytest.raises(ValueError, match="even nx, ny"):
        make_neumann_solver(7, 6, 1.0)


def test_projection_is_divergence_free_float32():
    nx, ny, h = 64, 32, 1 / 16
    rng = np.random.default_rng(2)
    u = rng.normal(size=(nx + 1, ny)).astype(np.float32)
    v = rng.normal(size=(nx, ny + 1)).astype(np.float32)
    v[:, 0] = v[:, -1] = 0
    u[-1] += u[0].mean() - u[-1].mean()  # net zero boundary flux
    solve = make_neumann_solver(nx, ny, h, jnp.float32)
    pu, pv, _ = jax.jit(lambda u, v: project(u, v, h, solve))(u, v)
    assert float(jnp.abs(divergence(pu, pv, h)).max()) <= 1e-5 * float(
        np.abs(u).max() / h
    )
    # boundary normal velocities are kept
    np.testing.assert_array_equal(np.asarray(pu[0]), u[0])
    np.testing.assert_array_equal(np.asarray(pv[:, 0]), v[:, 0])


def test_projection_is_idempotent(x64):
    nx, ny, h = 16, 12, 0.1
    rng = np.random.default_rng(3)
    u = rng.normal(size=(nx + 1, ny))
    v = rng.normal(size=(nx, ny + 1))
    v[:, 0] = v[:, -1] = 0
    u[-1] += u[0].mean() - u[-1].mean()
    solve = make_neumann_solver(nx, ny, h, jnp.float64)
    u1, v1, _ = project(u, v, h, solve)
    u2, v2, phi = project(u1, v1, h, solve)
    assert float(jnp.abs(phi).max()) < 1e-12
    np.testing.assert_allclose(np.asarray(u2), np.asarray(u1), atol=1e-12)
