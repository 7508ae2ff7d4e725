"""A policy trained by differentiating through the environment: truncated BPTT.

Beside TD3 (Fan et al., arXiv 2003.03419, Sec. 2.2), which learns ``Q`` from sampled
transitions and climbs it, a differentiable flow can give the policy gradient directly:
the return of a window of ``k`` actions is a differentiable function of the actor's
weights through every solver step, so

    theta <- Adam(theta, d/dtheta [ -(1/k) sum_{j<k} r(s_{j+1}) ]),
    s_{j+1} = f(s_j, pi_theta(o_j)),

with the window's first state held fixed (``stop_gradient``) and its last state carried
into the next window: backpropagation through time truncated to ``k`` actions, the
actor updated after every window (online, within the episode). Gradients through a
chaotic wake grow with ``k`` (the solver's tangent map has positive Lyapunov
exponents), so ``k`` trades the gradient's bias (short windows miss the delayed effect
of an action) against its variance and cost; :func:`window_gradients` measures the
norm and the agreement of gradients from different start states for each ``k``.

The actor is TD3's (``agents.networks.Actor``: 2 x 256 ReLU, ``tanh``), so the two
learners differ only in where their gradient comes from. The environment is any
gymnax-style environment whose ``step`` is differentiable in the action and the state
(``jaxflow.envs.cylinders.CylinderEnv``); it is not reset inside a window. Each action
is a ``jax.checkpoint`` group, so reverse mode stores one environment state per action
and recomputes the action's solver steps on the way back.
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Callable, Sequence
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax

from agents.networks import Actor
from jaxflow import paper


@dataclasses.dataclass(frozen=True)
class BPTTConfig:
    """Settings of the gradient-trained policy (static, hashable).

    ``window``: actions per gradient (k); ``learning_rate``: Adam's step on the actor
    (TD3's actor uses 1e-4 in Fan et al., Table 1); ``clip_norm``: optional global-norm
    clipping of the window's gradient (``None``: none, so the measured norms are the
    gradient's own); ``log_keys``: entries of the environment's ``info`` recorded per
    step.
    """

    window: int = 16
    learning_rate: float = paper.LEARNING_RATE
    hidden: tuple[int, ...] = paper.HIDDEN
    clip_norm: float | None = None
    log_keys: tuple[str, ...] = ("cd", "cl", "eps")

    def __post_init__(self):
        if not (isinstance(self.window, int) and self.window >= 1):
            raise ValueError(f"BPTTConfig.window must be an integer >= 1, got "
                             f"{self.window!r}")
        lr = self.learning_rate
        if not (isinstance(lr, int | float) and math.isfinite(lr) and lr > 0):
            raise ValueError(f"BPTTConfig.learning_rate must be positive, got {lr!r}")
        if not (self.hidden and all(isinstance(h, int) and h >= 1
                                    for h in self.hidden)):
            raise ValueError(f"BPTTConfig.hidden must be positive widths, got "
                             f"{self.hidden!r}")
        c = self.clip_norm
        if c is not None and not (math.isfinite(c) and c > 0):
            raise ValueError(
                f"BPTTConfig.clip_norm must be None or positive, got {c!r}")


class WindowResult(NamedTuple):
    """One window on the host: ``loss`` = -mean reward, ``grad_norm`` before any
    clipping, ``logs`` per step ``(k, ...)`` (``reward``, ``action`` and the
    ``log_keys``)."""

    episode: int  # 1-based
    window: int  # 1-based within the episode
    loss: float
    grad_norm: float
    logs: dict
    wall_s: float


class BPTT(NamedTuple):
    """The jitted pieces; build with :func:`make_bptt`."""

    config: BPTTConfig
    horizon: int
    init: Callable  # key -> (actor params, optimiser state)
    window_step: Callable  # (params, opt, env_state, obs, keys) -> ...
    act: Callable  # (params, obs) -> action
    objective: Callable  # (params, env_state, obs, keys) -> (loss, aux)


def make_bptt(env, env_params, config: BPTTConfig, horizon: int) -> BPTT:
    """Build the gradient-trained policy for ``env`` (episodes of ``horizon`` actions).

    ``window_step`` is one jitted program per window length (the episode's last window
    is shorter when ``k`` does not divide the horizon, and compiles once more).
    """
    if not isinstance(config, BPTTConfig):
        raise TypeError(f"expected a BPTTConfig, got {type(config).__name__}")
    if not (isinstance(horizon, int) and horizon >= 1):
        raise ValueError(f"horizon must be a positive integer, got {horizon!r}")
    action_dim = env.action_space(env_params).shape[0]
    obs_dim = env.observation_space(env_params).shape[0]
    actor = Actor(action_dim=action_dim, hidden=config.hidden)
    tx = optax.adam(config.learning_rate)
    if config.clip_norm is not None:
        tx = optax.chain(optax.clip_by_global_norm(config.clip_norm), tx)

    def init(key):
        params = actor.init(key, jnp.zeros((1, obs_dim), jnp.float32))
        return params, tx.init(params)

    def act(params, obs):
        return actor.apply(params, jnp.asarray(obs, jnp.float32))

    @jax.checkpoint
    def one_action(params, env_state, obs, key):
        action = act(params, obs)
        obs, env_state, reward, _, _, info = env.step(key, env_state, action,
                                                      env_params)
        logs = {k: info[k] for k in config.log_keys if k in info}
        return env_state, obs, reward, action, logs, info.get("failed", False)

    def objective(params, env_state, obs, keys):
        env_state, obs = jax.lax.stop_gradient((env_state, obs))

        def body(carry, key):
            s, o = carry
            s, o, r, a, logs, blew = one_action(params, s, o, key)
            return (s, o), {"reward": r, "action": a, "failed": blew, **logs}

        (env_state, obs), logs = jax.lax.scan(body, (env_state, obs), keys)
        return -jnp.mean(logs["reward"]), (env_state, obs, logs)

    grad_fn = jax.value_and_grad(objective, has_aux=True)

    @jax.jit
    def window_step(params, opt_state, env_state, obs, keys):
        (loss, (env_state, obs, logs)), grads = grad_fn(params, env_state, obs, keys)
        norm = optax.tree.norm(grads)
        finite = jnp.isfinite(norm) & jnp.isfinite(loss)
        updates, new_opt = tx.update(grads, opt_state, params)
        new_params = optax.apply_updates(params, updates)
        # A non-finite gradient leaves the actor as it was; the host stops the run.
        params, opt_state = jax.tree.map(
            lambda new, old: jnp.where(finite, new, old),
            (new_params, new_opt),
            (params, opt_state),
        )
        return params, opt_state, env_state, obs, loss, norm, logs

    return BPTT(config, horizon, jax.jit(init), window_step, jax.jit(act), objective)


class BPTTState(NamedTuple):
    """What a run carries between episodes (checkpointed by the entry point)."""

    params: Any
    opt_state: Any
    key: jax.Array
    episode: int  # episodes done


def init_state(bptt: BPTT, key: jax.Array) -> BPTTState:
    k_init, k_run = jax.random.split(key)
    params, opt_state = bptt.init(k_init)
    return BPTTState(params, opt_state, k_run, 0)


def window_lengths(horizon: int, window: int) -> list[int]:
    """The episode's windows: ``window`` actions each, the last one what is left."""
    full, rest = divmod(horizon, window)
    return [window] * full + ([rest] if rest else [])


def run_episode(
    bptt: BPTT,
    env,
    env_params,
    state: BPTTState,
    on_window: Callable[[WindowResult], None] | None = None,
) -> tuple[BPTTState, list[WindowResult]]:
    """One episode from ``env.reset``: a gradient step after every window.

    Raises ``FloatingPointError`` naming the episode and window when a loss or a
    gradient is not finite or the flow blew up (the state returned before it stands).
    """
    episode = state.episode + 1
    key, k_reset = jax.random.split(state.key)
    obs, env_state = env.reset(k_reset, env_params)
    params, opt_state = state.params, state.opt_state
    results = []
    for j, k in enumerate(window_lengths(bptt.horizon, bptt.config.window)):
        key, sub = jax.random.split(key)
        keys = jax.random.split(sub, k)
        t0 = time.perf_counter()
        params, opt_state, env_state, obs, loss, norm, logs = bptt.window_step(
            params, opt_state, env_state, obs, keys
        )
        loss, norm = float(loss), float(norm)
        logs = jax.tree.map(np.asarray, logs)
        wall = time.perf_counter() - t0
        if not (math.isfinite(loss) and math.isfinite(norm)) or logs["failed"].any():
            raise FloatingPointError(
                f"episode {episode}, window {j + 1} ({k} actions): the loss or its "
                f"gradient is not finite (loss {loss}, gradient norm {norm}) or the "
                "flow blew up; the actor before this window stands (try a shorter "
                "window or --clip-norm)"
            )
        result = WindowResult(episode, j + 1, loss, norm, logs, wall)
        results.append(result)
        if on_window is not None:
            on_window(result)
    return BPTTState(params, opt_state, key, episode), results


def window_gradients(
    bptt_for: Callable[[int], BPTT],
    params,
    starts: Sequence[tuple[Any, Any]],
    windows: Sequence[int],
    key: jax.Array,
    *,
    keep: dict | None = None,
) -> list[dict]:
    """The gradient of the window objective at fixed ``params`` for each window
    length, from each start ``(env_state, obs)``.

    ``bptt_for(k)`` builds the pieces for window ``k`` (only ``objective`` is used).
    Per window: the gradient norm at each start, the norm of the mean gradient over
    the starts against the mean deviation from it (``snr``: above 1 the starts agree
    on a direction, below 1 the gradient is mostly noise), the mean pairwise cosine
    between the starts' gradients, and the wall time of one gradient. ``keep``, a
    dict, receives each window's gradients ``(n_starts, n_weights)`` under ``k``, so
    a caller can compare windows from the same start (:func:`cosine_to`).
    """
    if not starts:
        raise ValueError("need at least one start state")
    rows = []
    for k in windows:
        objective = bptt_for(k).objective
        grad_fn = jax.jit(jax.grad(lambda p, s, o, ks, f=objective: f(p, s, o, ks)[0]))
        keys = jax.random.split(key, k)
        flat, walls = [], []
        for i, (s, o) in enumerate(starts):
            t0 = time.perf_counter()
            g = jax.block_until_ready(grad_fn(params, s, o, keys))
            if i:  # the first call compiles
                walls.append(time.perf_counter() - t0)
            flat.append(np.concatenate([np.ravel(x) for x in jax.tree.leaves(g)]))
        g = np.stack(flat).astype(np.float64)
        if keep is not None:
            keep[int(k)] = g
        norms = np.linalg.norm(g, axis=1)
        mean = g.mean(axis=0)
        spread = math.sqrt(float(np.mean(np.sum((g - mean) ** 2, axis=1))))
        unit = g / np.maximum(norms[:, None], 1e-300)
        cos = unit @ unit.T
        n = len(starts)
        pairs = (cos.sum() - np.trace(cos)) / (n * (n - 1)) if n > 1 else float("nan")
        rows.append({
            "window": int(k),
            "norm_median": float(np.median(norms)),
            "norm_min": float(norms.min()),
            "norm_max": float(norms.max()),
            "snr": float(np.linalg.norm(mean) / spread) if spread > 0 else float("inf"),
            "cosine_mean": float(pairs),
            "finite": bool(np.isfinite(g).all()),
            "wall_s": float(np.median(walls)) if walls else float("nan"),
        })
    return rows


def cosine_to(g: np.ndarray, reference: np.ndarray) -> float:
    """Mean over starts of the cosine between two windows' gradients from the same
    start: how far a short window's gradient points the way a long one's does."""
    num = np.sum(g * reference, axis=1)
    den = np.linalg.norm(g, axis=1) * np.linalg.norm(reference, axis=1)
    return float(np.mean(num / np.maximum(den, 1e-300)))
