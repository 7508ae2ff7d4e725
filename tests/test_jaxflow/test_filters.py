import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxflow import filters


def numpy_kalman(zs, q=0.25, r=11.0, x0=0.0, p0=1.0):
    """A plain reference: scalar random walk, one variance shared by the channels."""
    x = np.full(zs.shape[1], x0, float)
    p = p0
    out, gains = [], []
    for z in zs:
        m = p + q
        k = m / (m + r)
        x = x + k * (z - x)
        p = (1 - k) * m
        out.append(x.copy())
        gains.append(k)
    return np.array(out), np.array(gains)


def run(zs, params):
    state = filters.init(params, zs.shape[1])

    def body(s, z):
        s, out = filters.update(s, z, params)
        return s, out

    return jax.lax.scan(body, state, jnp.asarray(zs, jnp.float32))


def test_filter_started_from_the_first_observation():
    """``from_first``: the estimate starts at the first measurement (no lag from 0
    at the episode start); otherwise the same filter."""
    zs = np.random.default_rng(1).normal(2.0, 3.0, size=(50, 2))
    params = filters.KalmanParams(from_first=1.0)
    state = filters.init(params, 2, first=zs[0])
    np.testing.assert_allclose(np.asarray(state.x), zs[0], rtol=1e-6)
    outs = []
    for z in zs:
        state, out = filters.update(state, z, params)
        outs.append(np.asarray(out))
    ref, _ = numpy_kalman(zs, x0=0.0)
    expect, _ = numpy_kalman(zs, x0=zs[0])  # the same filter started at zs[0]
    np.testing.assert_allclose(np.array(outs), np.array(expect), rtol=1e-5, atol=1e-5)
    assert not np.allclose(np.array(outs)[:5], ref[:5], atol=0.1)  # x0 = 0 lags
    # off by default: the first measurement is ignored by init
    plain = filters.init(filters.KalmanParams(), 2, first=zs[0])
    np.testing.assert_array_equal(np.asarray(plain.x), np.zeros(2))


def test_filter_matches_numpy_reference():
    zs = np.random.default_rng(0).normal(1.2, 3.0, size=(300, 2))
    _, out = jax.jit(run)(zs, filters.KalmanParams())
    ref, _ = numpy_kalman(zs)
    np.testing.assert_allclose(np.asarray(out), ref, rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("q, r", [(0.25, 11.0), (1.0, 1.0), (0.01, 5.0)])
def test_steady_gain(q, r):
    _, gains = numpy_kalman(np.zeros((500, 1)), q=q, r=r)
    assert gains[-1] == pytest.approx(filters.steady_gain(q, r), rel=1e-9)
    state, _ = run(np.zeros((500, 1)), filters.KalmanParams(q=q, r=r))
    prior = float(state.p) + q
    assert prior / (prior + r) == pytest.approx(filters.steady_gain(q, r), rel=1e-4)


def test_paper_steady_gain_value():
    assert filters.steady_gain() == pytest.approx(0.1398, abs=5e-5)


def test_disabled_filter_passes_measurements_through():
    zs = np.random.default_rng(1).normal(size=(20, 2))
    _, out = run(zs, filters.KalmanParams(enabled=0.0))
    np.testing.assert_allclose(np.asarray(out), zs, rtol=1e-6)


def test_filter_vmaps_over_constants():
    zs = np.random.default_rng(2).normal(size=(50, 2))
    params = filters.KalmanParams(q=jnp.array([0.25, 1.0]), r=jnp.array([11.0, 2.0]))
    _, out = jax.vmap(
        run, in_axes=(None, filters.KalmanParams(0, 0, None, None, None, None))
    )(zs, params)
    for k, (q, r) in enumerate([(0.25, 11.0), (1.0, 2.0)]):
        ref, _ = numpy_kalman(zs, q=q, r=r)
        np.testing.assert_allclose(np.asarray(out[k]), ref, rtol=1e-5, atol=1e-5)
