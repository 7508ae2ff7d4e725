"""Actor and twin-critic networks of TD3.

Architecture of Fan et al. (arXiv 2003.03419, Sec. 2.2 and Table 1), which follows
Fujimoto et al. (2018, "Addressing Function Approximation Error in Actor-Critic
Methods", Sec. 6.1): two hidden layers of 256 ReLU units; the actor ends in ``tanh``
so that actions lie in the unit box ``[-1, 1]^m`` (the environment rescales them,
e.g. ``eps = a * eps_max``); each critic maps ``(s, a)`` to a scalar ``Q(s, a)``.
Weights are Glorot-uniform and biases zero, as in the paper's published code.

The two critics ``Q_1, Q_2`` are one module vmapped over a leading axis of size 2,
so their parameters are stacked and both are evaluated by one batched matmul.
"""

from collections.abc import Sequence

import flax.linen as nn
import jax.numpy as jnp

from jaxflow import paper

glorot_uniform = nn.initializers.glorot_uniform()
zeros = nn.initializers.zeros_init()


def _dense(features: int) -> nn.Dense:
    return nn.Dense(features, kernel_init=glorot_uniform, bias_init=zeros)


class Actor(nn.Module):
    """Deterministic policy ``pi(s) = tanh(W3 relu(W2 relu(W1 s + b1) + b2) + b3)``."""

    action_dim: int
    hidden: Sequence[int] = paper.HIDDEN

    @nn.compact
    def __call__(self, obs: jnp.ndarray) -> jnp.ndarray:
        x = obs
        for width in self.hidden:
            x = nn.relu(_dense(width)(x))
        return jnp.tanh(_dense(self.action_dim)(x))


class Critic(nn.Module):
    """One action-value network ``Q(s, a)`` on the concatenation ``[s, a]``."""

    hidden: Sequence[int] = paper.HIDDEN

    @nn.compact
    def __call__(self, obs: jnp.ndarray, action: jnp.ndarray) -> jnp.ndarray:
        x = jnp.concatenate([obs, action], axis=-1)
        for width in self.hidden:
            x = nn.relu(_dense(width)(x))
        return _dense(1)(x)[..., 0]


class TwinCritic(nn.Module):
    """The clipped double-Q pair ``(Q_1, Q_2)`` of Fujimoto et al. (2018), Eq. (10).

    Returns an array of shape ``(2, *batch)``. The critics share inputs but not
    parameters: ``nn.vmap`` gives each its own initialisation (``split_rngs``) and
    stacks their parameters on axis 0.
    """

    hidden: Sequence[int] = paper.HIDDEN

    @nn.compact
    def __call__(self, obs: jnp.ndarray, action: jnp.ndarray) -> jnp.ndarray:
        stacked = nn.vmap(
            Critic,
            variable_axes={"params": 0},
            split_rngs={"params": True},
            in_axes=None,
            out_axes=0,
            axis_size=2,
        )
        return stacked(hidden=tuple(self.hidden), name="q")(obs, action)
