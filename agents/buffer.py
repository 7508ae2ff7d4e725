"""Replay buffer as a pytree with static capacity (a ring buffer).

Fan et al. (arXiv 2003.03419, Sec. 2.2) keep one buffer of 10^6 transitions across
all episodes and sample mini-batches uniformly with replacement, as in TD3
(Fujimoto et al. 2018, Algorithm 1). Here the buffer is a frozen pytree of arrays
whose leading axis is the capacity, so it can live in a ``lax.scan`` carry, be
``vmap``ped over seeds and be serialised as plain arrays.

A transition stores ``terminated`` and ``truncated`` apart: the TD target
bootstraps through a time-limit truncation and stops only at a true terminal
state (our flow episodes end on a clock, not in a terminal state).
"""

from typing import NamedTuple

import jax
import jax.numpy as jnp
from flax import struct


class Transition(NamedTuple):
    """One transition ``(s, a, r, s', terminated, truncated)``, or a batch of them."""

    obs: jax.Array
    action: jax.Array
    reward: jax.Array
    next_obs: jax.Array
    terminated: jax.Array
    truncated: jax.Array


@struct.dataclass
class ReplayBuffer:
    """Ring buffer. ``data`` leaves have shape ``(capacity, ...)``.

    ``pointer`` is the slot the next transition goes to and ``size`` the number of
    valid slots (``<= capacity``). Both are int32 scalars; since every seed adds the
    same number of transitions they may be left unbatched under ``vmap`` (see
    ``vmap_axes``).
    """

    data: Transition
    pointer: jax.Array
    size: jax.Array

    @property
    def capacity(self) -> int:
        return self.data.reward.shape[-1]


def init(capacity: int, obs_dim: int, action_dim: int) -> ReplayBuffer:
    """An empty buffer of ``capacity`` float32 transitions."""
    if capacity < 1:
        raise ValueError(f"capacity must be positive, got {capacity}")
    if obs_dim < 1 or action_dim < 1:
        raise ValueError(f"need obs_dim, action_dim >= 1, got {obs_dim}, {action_dim}")
    data = Transition(
        obs=jnp.zeros((capacity, obs_dim), jnp.float32),
        action=jnp.zeros((capacity, action_dim), jnp.float32),
        reward=jnp.zeros((capacity,), jnp.float32),
        next_obs=jnp.zeros((capacity, obs_dim), jnp.float32),
        terminated=jnp.zeros((capacity,), jnp.bool_),
        truncated=jnp.zeros((capacity,), jnp.bool_),
    )
    zero = jnp.zeros((), jnp.int32)
    return ReplayBuffer(data=data, pointer=zero, size=zero)


def add(buffer: ReplayBuffer, batch: Transition) -> ReplayBuffer:
    """Append a batch of ``k`` transitions (leading axis ``k``), overwriting the oldest.

    Slot of the ``j``-th new transition: ``(pointer + j) mod capacity``.
    """
    capacity = buffer.capacity
    k = batch.reward.shape[0]
    if k > capacity:
        # Slots would collide within one scatter, whose order is unspecified.
        raise ValueError(f"cannot add {k} transitions to a buffer of {capacity}")
    slots = (buffer.pointer + jnp.arange(k, dtype=jnp.int32)) % capacity
    batch = jax.tree.map(lambda new, old: new.astype(old.dtype), batch, buffer.data)
    # Unique slots, so the scatter is a plain overwrite.
    data = jax.tree.map(
        lambda old, new: old.at[slots].set(new, unique_indices=True),
        buffer.data,
        batch,
    )
    return ReplayBuffer(
        data=data,
        pointer=(buffer.pointer + k) % capacity,
        size=jnp.minimum(buffer.size + k, capacity),
    )


def sample(buffer: ReplayBuffer, key: jax.Array, batch_size: int) -> Transition:
    """Uniform sample with replacement of ``batch_size`` valid transitions.

    The buffer must be non-empty; callers gate on ``size >= batch_size``
    (Fan et al. start training once the buffer holds one batch).
    """
    idx = jax.random.randint(key, (batch_size,), 0, buffer.size)
    return jax.tree.map(lambda x: jnp.take(x, idx, axis=0), buffer.data)


def vmap_axes(batched: bool = False) -> ReplayBuffer:
    """``in_axes``/``out_axes`` for a per-seed stack of buffers.

    Data is batched on axis 0; ``pointer`` and ``size`` are shared (``None``) unless
    ``batched`` is true, which keeps ``add`` a contiguous update instead of a
    per-seed scatter.
    """
    shared = 0 if batched else None
    return ReplayBuffer(
        data=Transition(*([0] * len(Transition._fields))),
        pointer=shared,
        size=shared,
    )
