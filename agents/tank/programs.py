"""The compiled pieces of the tank's agent: the per-step filter and actor, the
reward, the TD3 agent's initialisation and update, the replay buffer's.

Fan et al. (arXiv 2003.03419, Sec. 2.3 and 4): the measured ``(Cd, Cl)`` is filtered
(the Kalman filter of ``jaxflow.filters``), the actor answers the rotation rates, the
reward is ``jaxflow.envs.cylinders.reward`` of the next state.
"""

from __future__ import annotations

import functools
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

from agents import buffer as replay
from agents.td3 import TD3Config, make_td3
from jaxflow import filters
from jaxflow.envs.cylinders import reward


class Programs(NamedTuple):
    td3: Any
    policy_step: Any
    rewards: Any
    init_agent: Any
    init_buffer: Any
    store: Any
    update: Any


@functools.lru_cache(maxsize=8)
def programs(td3_config: TD3Config) -> Programs:
    """The jitted pieces of an agent, cached by the network and buffer shapes, so
    that agents built alike in one process (tests, notebooks) share their
    compilations. Hyperparameters, filter and reward constants are arguments."""
    td3 = make_td3(td3_config)
    one_action = td3_config.action_dim == 1

    def policy_step(agent, kf, z, key, hp, kp, stochastic: bool):
        """Filter the measured (Cd, Cl) (Fan et al. Sec. 2.3), then act."""
        kf, obs = filters.update(kf, z, kp)
        if stochastic:
            key, k_act = jax.random.split(key)
            a = td3.explore(agent, obs, k_act, hp)
        else:
            a = td3.act(agent, obs)
        if one_action:
            # The power task's eps2 = a eps_max = -eps1, as the simulated task
            # (CylinderTask.one_action) and TankEnv have it, so a policy moves
            # between them unchanged. The published server sent [a, -a]: the
            # same payload shape, the opposite labelling of the action.
            a = jnp.concatenate([-a, a])
        # One array back to the host: one transfer per request.
        return kf, key, jnp.concatenate([obs, a])

    def rewards(next_obs, action, env_params):
        """r(s_{i+1}, a_i) of ``jaxflow.envs.cylinders.reward`` per transition."""
        eps = action * env_params.eps_max
        return jax.vmap(reward, in_axes=(0, 0, 0, None))(
            next_obs[:, 0], next_obs[:, 1], eps, env_params
        )

    return Programs(
        td3=td3,
        policy_step=jax.jit(policy_step, static_argnames="stochastic"),
        rewards=jax.jit(rewards),
        # Jitted: eager, flax's init compiles dozens of small programs (~4 s).
        init_agent=jax.jit(td3.init),
        init_buffer=jax.jit(replay.init, static_argnums=(0, 1, 2)),
        store=jax.jit(replay.add),
        update=jax.jit(td3.update, static_argnums=3),
    )
