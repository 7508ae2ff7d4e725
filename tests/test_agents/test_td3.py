"""TD3 on probe problems with known answers, and its functional contracts.

Probes after the rejax/bsuite habit: constant reward gives ``Q = r / (1 - gamma)``
when episodes are only truncated (bootstrapping through the time limit) and
``Q = r`` when they terminate; ``reward = action`` drives the actor to the bound.
"""

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from agents import buffer as replay
from agents.networks import Actor, TwinCritic
from agents.td3 import TD3Config, TD3Params, make_td3, seed_keys, vmap_axes

SMALL = TD3Config(obs_dim=2, action_dim=1, hidden=(32, 32), batch_size=64, capacity=512)
# One agent and one jitted update shared by the tests, to compile each length once.
TD3_SMALL = make_td3(SMALL)
UPDATE = jax.jit(TD3_SMALL.update, static_argnames="n_updates")


def _probe_buffer(key, reward_fn, terminated, capacity=512, obs_dim=2):
    """A full buffer of random (s, a) with reward_fn(a) and fixed end flags."""
    k_obs, k_act, k_next = jax.random.split(key, 3)
    obs = jax.random.normal(k_obs, (capacity, obs_dim))
    action = jax.random.uniform(k_act, (capacity, 1), minval=-1.0, maxval=1.0)
    batch = replay.Transition(
        obs=obs,
        action=action,
        reward=reward_fn(action[:, 0]),
        next_obs=jax.random.normal(k_next, (capacity, obs_dim)),
        terminated=jnp.full((capacity,), terminated),
        truncated=jnp.full((capacity,), not terminated),
    )
    return replay.add(replay.init(capacity, obs_dim, 1), batch)


def _train(state, buf, key, hp, n_chunks):
    """n_chunks x 500 critic steps with the shared compiled update."""
    for k in jax.random.split(key, n_chunks):
        state, _ = UPDATE(state, buf, k, 500, hp)
    return state


# --- networks ---------------------------------------------------------------------


def test_networks_shapes_bounds_and_init():
    actor, critic = Actor(action_dim=2), TwinCritic()
    obs, act = jnp.ones((5, 3)) * 10.0, jnp.ones((5, 2))
    pa = actor.init(jax.random.PRNGKey(0), obs)
    pc = critic.init(jax.random.PRNGKey(1), obs, act)
    a = actor.apply(pa, obs)
    assert a.shape == (5, 2) and bool(jnp.all(jnp.abs(a) <= 1.0))
    assert critic.apply(pc, obs, act).shape == (2, 5)
    # Zero biases everywhere; Glorot-uniform kernels (var = 2 / (fan_in + fan_out)).
    for path, leaf in jax.tree_util.tree_leaves_with_path((pa, pc)):
        if "bias" in jax.tree_util.keystr(path):
            assert not np.any(np.asarray(leaf))
    hidden = np.asarray(pa["params"]["Dense_1"]["kernel"])
    assert hidden.shape == (256, 256)
    limit = np.sqrt(6.0 / 512)
    assert np.abs(hidden).max() <= limit
    np.testing.assert_allclose(hidden.var(), 2.0 / 512, rtol=0.05)
    # Twin critics: stacked on axis 0 and initialised independently.
    k = np.asarray(pc["params"]["q"]["Dense_1"]["kernel"])
    assert k.shape == (2, 256, 256) and not np.allclose(k[0], k[1])


# --- probes with known answers -----------------------------------------------------


@pytest.mark.parametrize(
    ("terminated", "gamma", "expected"),
    [(False, 0.8, 1.0 / (1.0 - 0.8)), (True, 0.8, 1.0)],
    ids=["truncated-bootstraps", "terminated-stops"],
)
def test_constant_reward_value(terminated, gamma, expected):
    td3 = TD3_SMALL
    buf = _probe_buffer(jax.random.PRNGKey(0), jnp.ones_like, terminated)
    # Fast targets so the fixed point is reached in a few thousand steps.
    hp = TD3Params(learning_rate=1e-3, gamma=gamma, tau=0.05)
    state = td3.init(jax.random.PRNGKey(1))
    state = _train(state, buf, jax.random.PRNGKey(2), hp, 6)
    q = td3.q_values(state, buf.data.obs[:256], buf.data.action[:256])
    np.testing.assert_allclose(np.asarray(q).mean(), expected, rtol=0.02)
    assert np.asarray(q).std() < 0.05 * expected
    assert int(state.step) == 3000


@pytest.mark.parametrize("sign", [1.0, -1.0])
def test_reward_equals_action_pushes_actor_to_bound(sign):
    td3 = TD3_SMALL
    buf = _probe_buffer(jax.random.PRNGKey(3), lambda a: sign * a, True)
    hp = TD3Params(learning_rate=1e-3)
    state = td3.init(jax.random.PRNGKey(4))
    state = _train(state, buf, jax.random.PRNGKey(5), hp, 3)
    a = td3.act(state, jax.random.normal(jax.random.PRNGKey(6), (128, 2)))
    assert float(jnp.min(sign * a)) > 0.95


# --- functional contracts ----------------------------------------------------------


def test_policy_delay_counter_carries_across_calls():
    td3 = TD3_SMALL
    buf = _probe_buffer(jax.random.PRNGKey(0), jnp.ones_like, False)
    hp, key = TD3Params(), jax.random.PRNGKey(1)
    s0 = td3.init(jax.random.PRNGKey(2))

    def up1(*args):
        return UPDATE(*args[:3], 1, args[3])

    s1, m1 = up1(s0, buf, key, hp)
    # Step 1: critic moves, actor and targets do not.
    chex.assert_trees_all_equal(s1.actor, s0.actor)
    chex.assert_trees_all_equal(s1.actor_target, s0.actor_target)
    chex.assert_trees_all_equal(s1.critic_target, s0.critic_target)
    assert not np.allclose(
        s1.critic["params"]["q"]["Dense_2"]["kernel"],
        s0.critic["params"]["q"]["Dense_2"]["kernel"],
    )
    assert np.isnan(m1["actor_loss"]).all()
    # Step 2 in a separate call: actor and targets move now.
    s2, m2 = up1(s1, buf, key, hp)
    assert int(s2.step) == 2 and np.isfinite(m2["actor_loss"]).all()
    for a, b in [(s2.actor, s1.actor), (s2.actor_target, s1.actor_target)]:
        leaf_a, leaf_b = jax.tree.leaves(a)[-1], jax.tree.leaves(b)[-1]
        assert not np.allclose(leaf_a, leaf_b)
    # An odd start shifts the pattern of a longer call.
    _, m3 = UPDATE(s1, buf, key, 4, hp)
    np.testing.assert_array_equal(
        np.isfinite(m3["actor_loss"]), [True, False, True, False]
    )


def test_jitted_equals_eager():
    td3 = TD3_SMALL
    buf = _probe_buffer(jax.random.PRNGKey(0), jnp.ones_like, False)
    hp, key = TD3Params(learning_rate=1e-3), jax.random.PRNGKey(1)
    s0 = td3.init(jax.random.PRNGKey(2))
    jitted, _ = UPDATE(s0, buf, key, 4, hp)
    # Un-jitted call (chex's "without_jit" variant): ops dispatched one by one.
    eager, _ = td3.update(s0, buf, key, 4, hp)
    chex.assert_trees_all_close(jitted, eager, rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize("batched_step", [False, True])
def test_vmapped_over_seeds_equals_looped(batched_step):
    td3 = TD3_SMALL
    keys = seed_keys(jax.random.PRNGKey(7), 3)
    hp = TD3Params(learning_rate=1e-3)

    def one(key):
        k_buf, k_init, k_up = jax.random.split(key, 3)
        buf = _probe_buffer(k_buf, jnp.ones_like, False)
        return buf, td3.init(k_init), k_up

    axes = vmap_axes(batched_step)
    bufs, states, kups = jax.vmap(one, out_axes=(replay.vmap_axes(True), axes, 0))(keys)
    vup = jax.jit(
        jax.vmap(
            lambda s, b, k: td3.update(s, b, k, 4, hp),
            in_axes=(axes, replay.vmap_axes(True), 0),
            out_axes=(axes, 0),
        )
    )
    batched, _ = vup(states, bufs, kups)
    assert batched.step.shape == ((3,) if batched_step else ())
    np.testing.assert_array_equal(batched.step, 4)
    for i, key in enumerate(keys):
        buf, state, k_up = one(key)
        looped, _ = UPDATE(state, buf, k_up, 4, hp)
        for name in ("actor", "critic", "actor_target", "critic_target", "actor_opt"):
            picked = jax.tree.map(lambda x, i=i: x[i], getattr(batched, name))
            chex.assert_trees_all_close(
                picked, getattr(looped, name), rtol=1e-5, atol=1e-6
            )


def test_seed_stream_independent_of_number_of_seeds():
    base = jax.random.PRNGKey(11)
    np.testing.assert_array_equal(seed_keys(base, 3), seed_keys(base, 5)[:3])
    td3 = TD3_SMALL
    # Seed 1 of a two-seed vmapped init equals seed 1 of a four-seed stream.
    two = jax.vmap(td3.init, out_axes=vmap_axes())(seed_keys(base, 2))
    alone = td3.init(seed_keys(base, 4)[1])
    chex.assert_trees_all_equal(jax.tree.map(lambda x: x[1], two.actor), alone.actor)


def test_traced_hyperparameters_do_not_retrace_and_vmap():
    td3 = TD3_SMALL
    buf = _probe_buffer(jax.random.PRNGKey(0), jnp.ones_like, False)
    s0, key = td3.init(jax.random.PRNGKey(1)), jax.random.PRNGKey(2)

    traces = []

    def step(state, params):
        traces.append(None)  # runs once per trace, not per call
        return td3.update(state, buf, key, 2, params)[0]

    step = jax.jit(step)

    a = step(s0, TD3Params(learning_rate=1e-3))
    b = step(s0, TD3Params(learning_rate=1e-4, gamma=0.9, explore_std=0.01))
    assert len(traces) == 1
    assert not np.allclose(
        a.critic["params"]["q"]["Dense_0"]["kernel"],
        b.critic["params"]["q"]["Dense_0"]["kernel"],
    )
    # vmap over a learning-rate sweep; lr = 0 leaves the critic unchanged.
    lrs = TD3Params(learning_rate=jnp.array([0.0, 1e-3]))
    axes = TD3Params(
        learning_rate=0,
        gamma=None,
        tau=None,
        target_noise=None,
        noise_clip=None,
        explore_std=None,
    )
    sweep = jax.vmap(lambda p: td3.update(s0, buf, key, 2, p)[0], in_axes=(axes,))
    swept = jax.jit(sweep)(lrs)
    chex.assert_trees_all_close(jax.tree.map(lambda x: x[0], swept.critic), s0.critic)


def test_explore_adds_clipped_noise():
    td3 = TD3_SMALL
    state = td3.init(jax.random.PRNGKey(0))
    obs = jnp.zeros((4096, 2))
    greedy = td3.act(state, obs)
    noisy = td3.explore(state, obs, jax.random.PRNGKey(1), TD3Params(explore_std=0.1))
    assert bool(jnp.all(jnp.abs(noisy) <= 1.0))
    np.testing.assert_allclose(np.std(noisy - greedy), 0.1, rtol=0.05)
    same = td3.explore(state, obs, jax.random.PRNGKey(1), TD3Params(explore_std=0.0))
    chex.assert_trees_all_close(same, greedy)


def test_config_validates_and_gates():
    with pytest.raises(ValueError):
        TD3Config(obs_dim=2, action_dim=1, batch_size=600, capacity=512)
    with pytest.raises(ValueError):
        TD3Config(obs_dim=2, action_dim=1, policy_delay=0)
    with pytest.raises(TypeError):
        make_td3({"obs_dim": 2})
    assert not SMALL.ready(63) and SMALL.ready(64)
    hash(SMALL)  # static under jit
