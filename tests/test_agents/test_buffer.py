"""Replay buffer: ring semantics, uniform sampling, pytree behaviour."""

import chex
import hypothesis.strategies as st
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings

from agents import buffer as replay


def _batch(start: int, k: int, obs_dim: int = 2, action_dim: int = 1):
    """k transitions whose reward is their global index, to track where they land."""
    idx = jnp.arange(start, start + k, dtype=jnp.float32)
    return replay.Transition(
        obs=jnp.tile(idx[:, None], (1, obs_dim)),
        action=jnp.tile(-idx[:, None], (1, action_dim)),
        reward=idx,
        next_obs=jnp.tile(idx[:, None] + 0.5, (1, obs_dim)),
        terminated=(jnp.arange(k) % 3) == 0,
        truncated=(jnp.arange(k) % 2) == 0,
    )


def test_init_shapes_and_static_capacity():
    b = replay.init(7, 3, 2)
    assert b.capacity == 7
    assert b.data.obs.shape == (7, 3) and b.data.next_obs.shape == (7, 3)
    assert b.data.action.shape == (7, 2) and b.data.reward.shape == (7,)
    assert b.data.terminated.dtype == jnp.bool_ and b.data.truncated.dtype == jnp.bool_
    assert int(b.size) == 0 and int(b.pointer) == 0
    # A pytree: its leaves are the six arrays and the two counters.
    assert len(jax.tree.leaves(b)) == 8


def test_init_rejects_bad_sizes():
    with pytest.raises(ValueError):
        replay.init(0, 1, 1)
    with pytest.raises(ValueError):
        replay.init(4, 0, 1)


def test_add_stores_fields_in_order():
    b = replay.add(replay.init(8, 2, 1), _batch(0, 5))
    assert int(b.size) == 5 and int(b.pointer) == 5
    np.testing.assert_array_equal(b.data.reward[:5], np.arange(5))
    np.testing.assert_array_equal(b.data.action[:5, 0], -np.arange(5))
    np.testing.assert_array_equal(b.data.next_obs[:5, 1], np.arange(5) + 0.5)
    np.testing.assert_array_equal(b.data.terminated[:5], np.arange(5) % 3 == 0)
    np.testing.assert_array_equal(b.data.truncated[:5], np.arange(5) % 2 == 0)
    # Untouched slots stay empty.
    np.testing.assert_array_equal(b.data.reward[5:], 0.0)


def test_wraparound_overwrites_oldest():
    b = replay.init(5, 2, 1)
    b = replay.add(b, _batch(0, 3))
    b = replay.add(b, _batch(3, 4))  # global indices 3..6: slots 3, 4, 0, 1
    assert int(b.size) == 5 and int(b.pointer) == 2
    np.testing.assert_array_equal(b.data.reward, [5, 6, 2, 3, 4])


def test_add_more_than_capacity_raises():
    with pytest.raises(ValueError):
        replay.add(replay.init(3, 2, 1), _batch(0, 4))


def test_jitted_add_equals_eager():
    b0 = replay.add(replay.init(6, 2, 1), _batch(0, 4))
    eager = replay.add(b0, _batch(4, 4))
    jitted = jax.jit(replay.add)(b0, _batch(4, 4))
    chex.assert_trees_all_equal(eager, jitted)


def test_sample_only_valid_and_uniform_with_replacement():
    b = replay.add(replay.init(1000, 2, 1), _batch(0, 10))
    s = jax.jit(replay.sample, static_argnums=2)(b, jax.random.PRNGKey(0), 20_000)
    r = np.asarray(s.reward)
    assert set(np.unique(r)) == set(range(10))  # never an empty slot
    counts = np.bincount(r.astype(int), minlength=10)
    # Uniform: each count ~ Binomial(20000, 0.1), std ~ 42.
    assert np.all(np.abs(counts - 2000) < 250)
    # Rows stay consistent across fields.
    np.testing.assert_array_equal(s.obs[:, 0], s.reward)
    np.testing.assert_array_equal(s.next_obs[:, 0], s.reward + 0.5)
    # With replacement: a batch larger than the content is fine.
    small = replay.sample(b, jax.random.PRNGKey(1), 64)
    assert small.reward.shape == (64,)


def test_vmapped_buffers_share_counters():
    axes = replay.vmap_axes()
    stacked = jax.vmap(lambda _: replay.init(4, 2, 1), out_axes=axes)(jnp.arange(3))
    batches = jax.vmap(lambda s: _batch(0, 3)._replace(reward=jnp.full(3, s)))(
        jnp.arange(3.0)
    )
    out = jax.vmap(replay.add, in_axes=(axes, 0), out_axes=axes)(stacked, batches)
    assert out.size.shape == () and int(out.size) == 3
    np.testing.assert_array_equal(out.data.reward[:, :3], [[0] * 3, [1] * 3, [2] * 3])


@settings(max_examples=15, deadline=None)
@given(
    capacity=st.integers(1, 6),
    sizes=st.lists(st.integers(1, 6), min_size=1, max_size=6),
)
def test_matches_python_ring_model(capacity, sizes):
    b = replay.init(capacity, 2, 1)
    model = [None] * capacity
    pointer, size, counter = 0, 0, 0
    for k in sizes:
        k = min(k, capacity)
        b = replay.add(b, _batch(counter, k))
        for j in range(k):
            model[(pointer + j) % capacity] = counter + j
        pointer, size, counter = (
            (pointer + k) % capacity,
            min(size + k, capacity),
            (counter + k),
        )
    assert int(b.pointer) == pointer and int(b.size) == size
    got = (
        np.asarray(b.data.reward)[:size]
        if size < capacity
        else np.asarray(b.data.reward)
    )
    want = [model[i] for i in range(size)] if size < capacity else model
    np.testing.assert_array_equal(got, want)
