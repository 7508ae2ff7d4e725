"""Twin Delayed DDPG (TD3) as pure functions, after Fujimoto et al. (2018).

Fujimoto, van Hoof, Meger, "Addressing Function Approximation Error in Actor-Critic
Methods", ICML 2018 (arXiv 1802.09477), Algorithm 1; with the settings and the
episodic protocol of Fan et al., "Reinforcement Learning for Active Flow Control in
Experiments" (arXiv 2003.03419, Sec. 2.2 and Table 1): act for one episode, then run
1000 critic updates with the actor and the targets updated every second one.

Per critic step, with a mini-batch ``(s, a, r, s', d)`` (``d`` = terminated):

* target policy smoothing (Fujimoto Eq. 14):
  ``a~ = clip(pi'(s') + clip(n, -c, c), -1, 1)``, ``n ~ N(0, sigma_t^2)``;
* clipped double-Q target (Eq. 10): ``y = r + gamma (1 - d) min_i Q'_i(s', a~)``,
  which bootstraps through a time-limit truncation (only ``terminated`` stops it);
* critic loss ``sum_i mean (Q_i(s, a) - y)^2``, one Adam step.

Every ``policy_delay``-th critic step (Sec. 5.2, "delayed policy updates"):

* deterministic policy gradient on ``-mean Q_1(s, pi(s))`` (Eq. 6), one Adam step;
* soft target updates ``theta' <- tau theta + (1 - tau) theta'``.

Shapes and loop lengths live in the frozen ``TD3Config``; the values one may vmap
or differentiate (learning rate, gamma, tau, noises) live in the ``TD3Params``
pytree and are passed on every call. ``update`` runs all ``n_updates`` critic steps
as one ``lax.scan``; the warm-up gate (no update until the buffer holds one batch,
Fan et al.) is the caller's, decided outside the scan (see ``TD3Config.ready``),
because a ``lax.cond`` around the scan becomes a ``select`` of both branches under
``vmap``.
"""

import dataclasses
import math
from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import struct

from agents import buffer as replay
from agents.networks import Actor, Critic, TwinCritic
from jaxflow import paper

Params = Any


@dataclasses.dataclass(frozen=True)
class TD3Config:
    """Settings that fix shapes and loop structure (hashable, static under jit).

    Defaults are Fan et al. (arXiv 2003.03419), Table 1.
    """

    obs_dim: int
    action_dim: int
    hidden: tuple[int, ...] = paper.HIDDEN
    batch_size: int = paper.BATCH_SIZE
    capacity: int = paper.BUFFER_CAPACITY
    policy_delay: int = paper.POLICY_DELAY

    def __post_init__(self):
        for name in ("obs_dim", "action_dim", "batch_size", "capacity",
                     "policy_delay"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int | np.integer):
                raise ValueError(
                    f"TD3Config.{name} must be an integer, got {value!r}"
                )
        if self.obs_dim < 1 or self.action_dim < 1:
            raise ValueError(
                f"TD3Config.obs_dim and action_dim must be >= 1, got "
                f"{self.obs_dim}, {self.action_dim}"
            )
        if not isinstance(self.hidden, tuple | list) or not self.hidden or any(
            isinstance(w, bool) or not isinstance(w, int | np.integer) or w < 1
            for w in self.hidden
        ):
            raise ValueError(
                "TD3Config.hidden must be a non-empty sequence of layer widths >= 1 "
                f"(e.g. (256, 256)), got {self.hidden!r}"
            )
        object.__setattr__(self, "hidden", tuple(int(w) for w in self.hidden))
        if self.batch_size < 1 or self.capacity < self.batch_size:
            raise ValueError(
                f"need 1 <= batch_size <= capacity, got {self.batch_size}, "
                f"{self.capacity}"
            )
        if self.policy_delay < 1:
            raise ValueError(f"policy_delay must be >= 1, got {self.policy_delay}")

    def ready(self, buffer_size: int) -> bool:
        """Warm-up gate, decided on the host: train once the buffer holds a batch."""
        return int(buffer_size) >= self.batch_size


@struct.dataclass
class TD3Params:
    """Traced hyperparameters (a pytree: vmap or differentiate over them).

    Defaults are Fan et al., Table 1 (drag task); ``explore_std`` is the std of the
    Gaussian exploration noise on the unit-box action (0.01 for the power task).
    """

    learning_rate: float = paper.LEARNING_RATE
    gamma: float = paper.GAMMA
    tau: float = paper.TAU
    target_noise: float = paper.TARGET_NOISE
    noise_clip: float = paper.NOISE_CLIP
    explore_std: float = paper.EXPLORE_STD

    def __post_init__(self):
        # Python numbers are checked; arrays and tracers (vmap, grad) pass.
        bounds = {
            # 0 is allowed (frozen networks or targets; also vmap axis specs).
            "learning_rate": (0.0, True, None),
            "gamma": (0.0, True, 1.0),
            "tau": (0.0, True, 1.0),
            "target_noise": (0.0, True, None),
            "noise_clip": (0.0, True, None),
            "explore_std": (0.0, True, None),
        }
        for name, (low, inclusive, high) in bounds.items():
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int | float):
                continue
            ok = math.isfinite(value) and (value >= low if inclusive else value > low)
            ok = ok and (high is None or value <= high)
            if not ok:
                lo = f"{'>=' if inclusive else '>'} {low:g}"
                hi = "" if high is None else f" and <= {high:g}"
                raise ValueError(
                    f"TD3Params.{name} must be a finite number {lo}{hi}, "
                    f"got {value!r}"
                )


@struct.dataclass
class TD3State:
    """Everything that evolves: networks, targets, Adam moments and the counter.

    ``step`` counts critic updates over the whole run, so the policy delay carries
    across ``update`` calls (across episodes).
    """

    actor: Params
    critic: Params
    actor_target: Params
    critic_target: Params
    actor_opt: optax.OptState
    critic_opt: optax.OptState
    step: jax.Array


class TD3(NamedTuple):
    """The closures returned by ``make_td3``."""

    config: TD3Config
    init: Callable[[jax.Array], TD3State]
    act: Callable[[TD3State, jax.Array], jax.Array]
    explore: Callable[[TD3State, jax.Array, jax.Array, TD3Params], jax.Array]
    update: Callable[..., tuple[TD3State, dict]]
    q_values: Callable[[TD3State, jax.Array, jax.Array], jax.Array]


def vmap_axes(batched_step: bool = False) -> TD3State:
    """``in_axes``/``out_axes`` for a per-seed stack of agent states.

    The critic-step counter is the same for every seed, so by default it is left
    unbatched (``None``): the policy-delay ``lax.cond`` inside ``update`` then stays
    a real branch under ``vmap`` instead of computing the actor step every time.
    """
    return TD3State(0, 0, 0, 0, 0, 0, 0 if batched_step else None)


def seed_keys(base: jax.Array, n_seeds: int) -> jax.Array:
    """Per-seed keys ``fold_in(base, seed)``: seed ``i``'s stream is independent of
    how many seeds run beside it (a ``split`` would change them all)."""
    seeds = jnp.arange(n_seeds, dtype=jnp.uint32)
    return jax.vmap(jax.random.fold_in, in_axes=(None, 0))(base, seeds)


def _soft_update(target: Params, online: Params, tau: jax.Array) -> Params:
    """Polyak averaging ``theta' <- tau theta + (1 - tau) theta'`` (Algorithm 1)."""
    return jax.tree.map(lambda t, o: t + tau * (o - t), target, online)


def _first_critic(critic_params: Params) -> Params:
    """Parameters of ``Q_1`` alone, so the actor loss does not evaluate ``Q_2``."""
    return {"params": jax.tree.map(lambda x: x[0], critic_params["params"]["q"])}


def make_td3(config: TD3Config) -> TD3:
    """Build the TD3 closures for ``config``; see the module docstring."""
    if not isinstance(config, TD3Config):
        raise TypeError(f"expected a TD3Config, got {type(config).__name__}")
    actor_net = Actor(action_dim=config.action_dim, hidden=config.hidden)
    critic_net = TwinCritic(hidden=config.hidden)
    q1_net = Critic(hidden=config.hidden)
    # Adam without its step size: the learning rate is a traced TD3Params value.
    adam = optax.scale_by_adam()

    def init(key: jax.Array) -> TD3State:
        k_actor, k_critic = jax.random.split(key)
        obs = jnp.zeros((1, config.obs_dim), jnp.float32)
        action = jnp.zeros((1, config.action_dim), jnp.float32)
        actor = actor_net.init(k_actor, obs)
        critic = critic_net.init(k_critic, obs, action)
        return TD3State(
            actor=actor,
            critic=critic,
            actor_target=actor,
            critic_target=critic,
            actor_opt=adam.init(actor),
            critic_opt=adam.init(critic),
            step=jnp.zeros((), jnp.int32),
        )

    def act(state: TD3State, obs: jax.Array) -> jax.Array:
        """Deterministic action ``pi(s)`` in ``[-1, 1]^m``."""
        return actor_net.apply(state.actor, obs)

    def explore(
        state: TD3State, obs: jax.Array, key: jax.Array, params: TD3Params
    ) -> jax.Array:
        """Behaviour policy ``clip(pi(s) + N(0, std^2), -1, 1)`` (Algorithm 1)."""
        a = act(state, obs)
        noise = params.explore_std * jax.random.normal(key, a.shape, a.dtype)
        return jnp.clip(a + noise, -1.0, 1.0)

    def q_values(state: TD3State, obs: jax.Array, action: jax.Array) -> jax.Array:
        """``(Q_1, Q_2)`` of the online critics, shape ``(2, *batch)``."""
        return critic_net.apply(state.critic, obs, action)

    def adam_step(grads, opt_state, params, lr):
        updates, opt_state = adam.update(grads, opt_state, params)
        updates = jax.tree.map(lambda u: -lr * u, updates)
        return optax.apply_updates(params, updates), opt_state

    def critic_step(state, batch, key, hp):
        # Target policy smoothing, Fujimoto Eq. (14).
        a_next = actor_net.apply(state.actor_target, batch.next_obs)
        noise = hp.target_noise * jax.random.normal(key, a_next.shape, a_next.dtype)
        noise = jnp.clip(noise, -hp.noise_clip, hp.noise_clip)
        a_next = jnp.clip(a_next + noise, -1.0, 1.0)
        # Clipped double Q, Eq. (10); bootstrap unless truly terminated.
        q_next = critic_net.apply(state.critic_target, batch.next_obs, a_next)
        not_done = 1.0 - batch.terminated.astype(q_next.dtype)
        y = batch.reward + hp.gamma * not_done * jnp.min(q_next, axis=0)
        y = jax.lax.stop_gradient(y)

        def loss_fn(critic):
            q = critic_net.apply(critic, batch.obs, batch.action)
            return jnp.sum(jnp.mean((q - y) ** 2, axis=-1))

        loss, grads = jax.value_and_grad(loss_fn)(state.critic)
        critic, critic_opt = adam_step(
            grads, state.critic_opt, state.critic, hp.learning_rate
        )
        state = state.replace(critic=critic, critic_opt=critic_opt, step=state.step + 1)
        return state, loss

    def actor_step(state, batch, hp):
        q1 = _first_critic(state.critic)

        def loss_fn(actor):
            # Deterministic policy gradient, Fujimoto Eq. (6), through Q_1 only.
            action = actor_net.apply(actor, batch.obs)
            return -jnp.mean(q1_net.apply(q1, batch.obs, action))

        loss, grads = jax.value_and_grad(loss_fn)(state.actor)
        actor, actor_opt = adam_step(
            grads, state.actor_opt, state.actor, hp.learning_rate
        )
        state = state.replace(
            actor=actor,
            actor_opt=actor_opt,
            actor_target=_soft_update(state.actor_target, actor, hp.tau),
            critic_target=_soft_update(state.critic_target, state.critic, hp.tau),
        )
        return state, loss

    def update(
        state: TD3State,
        buffer: replay.ReplayBuffer,
        key: jax.Array,
        n_updates: int,
        params: TD3Params,
    ) -> tuple[TD3State, dict]:
        """Run ``n_updates`` critic steps (one ``lax.scan``); actor and targets after
        every ``policy_delay``-th critic step, counted by ``state.step`` across calls.

        ``n_updates`` is static (mark it so under ``jit``). The buffer must already
        hold at least one batch; gate on ``config.ready`` outside. Returns the new
        state and per-step metrics ``critic_loss`` and ``actor_loss`` (NaN on steps
        without an actor update).
        """
        if int(n_updates) < 1:
            raise ValueError(f"n_updates must be >= 1, got {n_updates}")

        def body(state, key):
            k_sample, k_noise = jax.random.split(key)
            batch = replay.sample(buffer, k_sample, config.batch_size)
            state, critic_loss = critic_step(state, batch, k_noise, params)
            # A real branch when `step` is unbatched (see vmap_axes).
            state, actor_loss = jax.lax.cond(
                state.step % config.policy_delay == 0,
                lambda s: actor_step(s, batch, params),
                lambda s: (s, jnp.full((), jnp.nan, critic_loss.dtype)),
                state,
            )
            return state, {"critic_loss": critic_loss, "actor_loss": actor_loss}

        keys = jax.random.split(key, int(n_updates))
        return jax.lax.scan(body, state, keys)

    return TD3(
        config=config,
        init=init,
        act=act,
        explore=explore,
        update=update,
        q_values=q_values,
    )
