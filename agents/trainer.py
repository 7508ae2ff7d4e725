"""One seed-vmapped TD3 trainer for every gymnax-style environment.

The training protocol of Fan et al. (arXiv 2003.03419, Sec. 2.2): act for a whole
episode with the current policy plus Gaussian noise, store the transitions in a replay
buffer kept across episodes, then run 1000 critic updates (actor and targets every
second one, Fujimoto et al. 2018, Algorithm 1), once the buffer holds one batch. The
usual online protocol (one update per environment step) runs on the same pieces.

``make_trainer(env, env_params, td3_config, train_config)`` returns pure, jitted,
seed-vmapped pieces, in the manner of purejaxrl's ``make_train``:

* ``init(keys) -> Carry``: agent, buffer, environment state and key per seed;
* ``begin(carry) -> carry``: start an episode (a reset, for environments that do not
  reset themselves);
* ``act(carry, hp, start, mode) -> (carry, transitions, logs)``: ``chunk`` steps of
  acting for all seeds, compiled once; the host calls it until the episode is done, so
  a long episode reports progress between chunks;
* ``store(carry, transitions)``: add a finished episode to the buffers;
* ``update(carry, hp) -> (carry, critic_loss)``: the ``n_updates`` critic updates;
* ``evaluate_begin`` / ``evaluate``: the deterministic policy ``pi(s)`` from fresh
  episodes, chunked like ``act``.

``train_loop`` is the host loop over episodes that every entry point uses: it gates the
first update on the buffer size, stops on an environment's failure without storing the
episode, evaluates, and writes an atomic checkpoint after every episode, from which a
resumed run continues bit for bit.

The trainer knows no solver and no tank. What it asks of an environment beyond
gymnax's ``reset``/``step`` (each optional):

* ``info["failed"]`` (bool): this step failed (a simulation blew up, a rig's link was
  lost); the episode is then neither stored nor checkpointed;
* ``env.failure_error(*, seed, episode, step, t) -> Exception``: the error to raise
  for such a failure, in the environment's own words (else :class:`EpisodeFailed`);
* ``env.offline()``: a context inside which steps answer without touching anything
  outside the program (a rig), so :func:`precompile` can compile before the first
  real step;
* ``info[TrainConfig.time_key]``: the time of a step, for the error message.

Two environment adapters (``TrainConfig.auto_reset``): gymnax environments reset
themselves when an episode ends and report the true successor in
``info["final_observation"]``; the flow environments do not, so ``begin`` resets them
and the successor is the returned observation. The seed axis is a ``vmap`` axis; with
several devices it is sharded over a mesh with one ``seed`` axis (``jax.sharding``),
those of several processes too (after ``jax.distributed.initialize()``: the carry is
then one global array per leaf, each process holding its own seeds; :func:`host`
gathers what the host reads, and every process must call it together).
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Callable
from functools import partial
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from agents import buffer as replay
from agents import checkpoint
from agents.td3 import (
    TD3Config,
    TD3Params,
    TD3State,
    make_td3,
    seed_keys,
    vmap_axes,
)
from jaxflow import paper

MODES = ("random", "explore", "online")


class EpisodeFailed(RuntimeError):
    """An environment reported a failed step (``info["failed"]``) and named no error
    of its own (``env.failure_error``).

    Raised by :func:`train_loop` before the episode is stored or checkpointed, so the
    last checkpoint stands. ``seed``, ``episode`` (1-based), ``step`` and ``t`` say
    where.
    """

    def __init__(self, message: str, *, seed: int, episode: int, step: int, t=None):
        super().__init__(message)
        self.seed, self.episode, self.step, self.t = seed, episode, step, t


class UpdateBeforeReady(RuntimeError):
    """An update was asked for before the replay buffer held one batch."""


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    """Shape- and loop-fixing settings of a training run (static, hashable).

    ``horizon``: environment steps per episode. ``chunk``: steps per compiled acting
    call (``None``: the whole episode); the last chunk is padded with skipped steps
    when ``chunk`` does not divide ``horizon``. ``n_updates``: critic updates after
    each episode (the episodic protocol; Fan et al.: 1000), or ``None`` for one update
    per step (online). ``warmup_episodes``: episodes of uniform random actions first.
    ``auto_reset``: the environment resets itself (gymnax); otherwise ``begin`` resets
    it. ``log_keys``: ``info`` entries recorded at every step. ``time_key``: the
    ``info`` entry of a step's time, named in a failure's message (the module
    docstring says how an environment reports a failure).
    """

    horizon: int
    n_seeds: int = 1
    chunk: int | None = None
    n_updates: int | None = paper.UPDATES_PER_EPISODE
    warmup_episodes: int = 0
    eval_episodes: int = 1
    auto_reset: bool = False
    log_keys: tuple[str, ...] = ()
    time_key: str = "t"

    def __post_init__(self):
        for name in ("horizon", "n_seeds", "eval_episodes"):
            value = getattr(self, name)
            if not (isinstance(value, int | np.integer) and value >= 1):
                raise ValueError(
                    f"TrainConfig.{name} must be an integer >= 1, got {value!r}"
                )
        if self.chunk is not None and not (
            isinstance(self.chunk, int | np.integer) and self.chunk >= 1
        ):
            raise ValueError(
                f"TrainConfig.chunk must be None or an integer >= 1, got {self.chunk!r}"
            )
        if self.n_updates is not None and not (
            isinstance(self.n_updates, int | np.integer) and self.n_updates >= 1
        ):
            raise ValueError(
                f"TrainConfig.n_updates must be None (online) or an "
                f"integer >= 1, got {self.n_updates!r}"
            )
        if not (isinstance(self.warmup_episodes, int) and self.warmup_episodes >= 0):
            raise ValueError(
                f"TrainConfig.warmup_episodes must be an integer >= 0, "
                f"got {self.warmup_episodes!r}"
            )
        object.__setattr__(self, "log_keys", tuple(self.log_keys))
        if self.chunk is not None:
            object.__setattr__(self, "chunk", min(int(self.chunk), self.horizon))

    @property
    def steps_per_call(self) -> int:
        return self.horizon if self.chunk is None else self.chunk

    @property
    def n_chunks(self) -> int:
        return math.ceil(self.horizon / self.steps_per_call)

    @property
    def online(self) -> bool:
        return self.n_updates is None


@struct.dataclass
class Carry:
    """Per-seed training state carried from episode to episode."""

    agent: TD3State
    buffer: replay.ReplayBuffer
    env_state: Any
    obs: jax.Array
    key: jax.Array


class EvalCarry(NamedTuple):
    """Per-seed, per-evaluation-episode state of a deterministic evaluation."""

    env_state: Any
    obs: jax.Array
    total: jax.Array  # undiscounted return so far
    alive: jax.Array  # no termination or truncation yet
    key: jax.Array


def carry_axes() -> Carry:
    """vmap axes: everything per seed except the shared counters (see vmap_axes)."""
    return Carry(vmap_axes(), replay.vmap_axes(), 0, 0, 0)


def seed_mesh(n_seeds: int, devices=None) -> Mesh | None:
    """A one-axis ``seed`` mesh over the devices, or None on one device.

    Seeds are split evenly, so ``n_seeds`` must be a multiple of the device count.
    """
    devices = jax.devices() if devices is None else list(devices)
    if len(devices) < 2:
        return None
    if n_seeds % len(devices):
        raise ValueError(
            f"{n_seeds} seeds cannot be split evenly over {len(devices)} devices; "
            "choose a multiple of the device count"
        )
    return Mesh(np.asarray(devices), ("seed",))


def shard_seeds(tree: Any, axes: Any, mesh: Mesh | None) -> Any:
    """Place ``tree`` on ``mesh``: leaves with axis 0 split over ``seed``, the shared
    counters (axis ``None``) replicated. A no-op without a mesh.

    With several processes (``jax.distributed``) the mesh spans devices this process
    cannot address: ``tree`` then holds the whole value in every process (computed
    alike in each, from the same keys), and each process places its own slices of it
    into one global array (:func:`global_array`).
    """
    if mesh is None:
        return tree
    split = NamedSharding(mesh, PartitionSpec("seed"))
    whole = NamedSharding(mesh, PartitionSpec())

    def place(axis, subtree):
        sharding = whole if axis is None else split
        if sharding.is_fully_addressable:
            return jax.tree.map(lambda x: jax.device_put(x, sharding), subtree)
        return jax.tree.map(lambda x: global_array(x, sharding), subtree)

    return jax.tree.map(place, axes, tree, is_leaf=lambda x: x is None)


def per_shard(fn: Callable, in_axes: Any, out_axes: Any, mesh: Mesh | None):
    """``fn`` (a seed-vmapped function with these vmap axes) run by each device on its
    own seeds (``jax.shard_map``), or ``fn`` itself without a mesh.

    Left to jit's automatic partitioning, a vmapped flow step is not split by seed:
    the partitioner all-gathers every FFT's input and each device transforms every
    seed's field (12 all-gathers in 4 steps of a tiny grid), so two processes of one
    seed each ran 2.4x slower than one process holding both (BENCHMARKS.md, "The seed
    axis across processes"). The seeds never interact, so each device steps its own;
    the shared counters (axis ``None``) are computed alike on every device.
    """
    if mesh is None:
        return fn

    def specs(axes):
        return jax.tree.map(
            lambda a: PartitionSpec() if a is None else PartitionSpec("seed"),
            axes,
            is_leaf=lambda a: a is None,
        )

    return jax.shard_map(
        fn,
        mesh=mesh,
        in_specs=specs(in_axes),
        out_specs=specs(out_axes),
        # The shared counters are computed alike on every device, and a padded
        # chunk's skipped steps return unvarying zeros beside varying steps.
        check_vma=False,
    )


def global_array(x, sharding) -> jax.Array:
    """``x`` (the whole value, alike in every process) as one array placed by
    ``sharding`` over the devices of every process: each process fills its own
    devices' slices (``jax.make_array_from_callback``). Typed keys keep their kind."""
    if isinstance(x, jax.Array) and jnp.issubdtype(x.dtype, jax.dtypes.prng_key):
        data = global_array(jax.random.key_data(x), sharding)
        return jax.random.wrap_key_data(data, impl=jax.random.key_impl(x))
    value = np.asarray(x)
    return jax.make_array_from_callback(value.shape, sharding, lambda i: value[i])


class Trainer(NamedTuple):
    """The jitted, seed-vmapped pieces returned by :func:`make_trainer`."""

    env: Any
    env_params: Any
    td3_config: TD3Config
    config: TrainConfig
    td3: Any
    mesh: Mesh | None
    init: Callable
    begin: Callable
    act: Callable
    store: Callable
    update: Callable
    evaluate_begin: Callable
    evaluate: Callable
    to_env: Callable


def seed_vmapped_update(td3, n_updates: int) -> Callable:
    """``(agents, buffers, keys, hp) -> (agents, metrics)``: ``n_updates`` critic
    updates for a stack of seeds, each with its own buffer and key, the critic-step
    counter and the buffer counters shared (``vmap_axes``), so the policy-delay branch
    stays a real branch. The trainer's ``update`` and the TD3 benchmark both use it."""
    return jax.vmap(
        lambda agent, buf, key, hp: td3.update(agent, buf, key, n_updates, hp),
        in_axes=(vmap_axes(), replay.vmap_axes(), 0, None),
        out_axes=(vmap_axes(), 0),
    )


def _box(space, dim):
    low = jnp.broadcast_to(jnp.asarray(space.low, jnp.float32), (dim,))
    high = jnp.broadcast_to(jnp.asarray(space.high, jnp.float32), (dim,))
    return low, high


def make_trainer(
    env, env_params, td3_config: TD3Config, config: TrainConfig, *, devices=None
) -> Trainer:
    """Build the trainer's pieces for ``env`` (see the module docstring).

    Actions live in ``[-1, 1]^m`` for the agent and are mapped affinely onto the
    environment's action box.
    """
    if not isinstance(td3_config, TD3Config):
        raise TypeError(f"expected a TD3Config, got {type(td3_config).__name__}")
    if not isinstance(config, TrainConfig):
        raise TypeError(f"expected a TrainConfig, got {type(config).__name__}")
    obs_dim = int(np.prod(env.observation_space(env_params).shape))
    act_dim = int(np.prod(env.action_space(env_params).shape))
    if (obs_dim, act_dim) != (td3_config.obs_dim, td3_config.action_dim):
        raise ValueError(
            f"the environment has obs_dim {obs_dim} and action_dim {act_dim}, the "
            f"TD3Config {td3_config.obs_dim} and {td3_config.action_dim}"
        )
    td3 = make_td3(td3_config)
    low, high = _box(env.action_space(env_params), act_dim)
    length = config.steps_per_call
    mesh = seed_mesh(config.n_seeds, devices)
    axes = carry_axes()

    def to_env(action):
        return low + 0.5 * (action + 1.0) * (high - low)

    def flat_obs(obs):
        return jnp.asarray(obs, jnp.float32).reshape(obs_dim)

    def successor(obs, info):
        if config.auto_reset:  # gymnax: obs is already the next episode's first
            return flat_obs(info["final_observation"])
        return flat_obs(obs)

    def step_log(reward, info):
        log = {"reward": jnp.asarray(reward, jnp.float32)}
        for k in config.log_keys:
            log[k] = info[k]
        if "failed" in info:
            log["failed"] = jnp.asarray(info["failed"], bool)
            if config.time_key in info:
                log["time"] = info[config.time_key]
        return log

    def padded_scan(body, carry, start):
        """``length`` steps of ``body(carry, i)``; steps at ``i >= horizon`` are
        skipped. ``start`` is unbatched, so the ``cond`` stays a real branch under
        ``vmap`` (no wasted environment steps in the padding)."""
        steps = start + jnp.arange(length, dtype=jnp.int32)
        if config.horizon % length == 0:
            return jax.lax.scan(body, carry, steps)
        shapes = jax.eval_shape(body, carry, steps[0])[1]

        def guarded(c, i):
            def skip(c):
                return c, jax.tree.map(lambda s: jnp.zeros(s.shape, s.dtype), shapes)

            return jax.lax.cond(i < config.horizon, lambda c: body(c, i), skip, c)

        return jax.lax.scan(guarded, carry, steps)

    # -- per-seed pure functions ----------------------------------------------------
    def init_one(key):
        k_agent, k_env, key = jax.random.split(key, 3)
        if config.auto_reset:
            obs, env_state = env.reset(k_env, env_params)
        else:
            # ``begin`` resets before every episode, so ``init`` leaves the
            # environment alone: zeros of the reset's shapes. (A reset may act on
            # the world, e.g. start a rig's run; it must not run at build time.)
            shapes = jax.eval_shape(env.reset, k_env, env_params)
            obs, env_state = jax.tree.map(lambda s: jnp.zeros(s.shape, s.dtype), shapes)
        return Carry(
            agent=td3.init(k_agent),
            buffer=replay.init(td3_config.capacity, obs_dim, act_dim),
            env_state=env_state,
            obs=flat_obs(obs),
            key=key,
        )

    def begin_one(c: Carry):
        if config.auto_reset:
            return c
        key, k_reset = jax.random.split(c.key)
        obs, env_state = env.reset(k_reset, env_params)
        return c.replace(env_state=env_state, obs=flat_obs(obs), key=key)

    def act_one(c: Carry, hp: TD3Params, start, mode: str):
        def body(c: Carry, i):
            key, k_act, k_env, k_up = jax.random.split(c.key, 4)
            if mode == "random":
                action = jax.random.uniform(k_act, (act_dim,), minval=-1.0, maxval=1.0)
            else:
                action = td3.explore(c.agent, c.obs, k_act, hp)
            obs, env_state, reward, term, trunc, info = env.step(
                k_env, c.env_state, to_env(action), env_params
            )
            transition = replay.Transition(
                obs=c.obs,
                action=action,
                reward=jnp.asarray(reward, jnp.float32),
                next_obs=successor(obs, info),
                terminated=jnp.asarray(term, bool),
                truncated=jnp.asarray(trunc, bool),
            )
            agent, buf = c.agent, c.buffer
            if mode == "online":
                # The online protocol's updates need each transition at once.
                buf = replay.add(buf, jax.tree.map(lambda x: x[None], transition))
                agent, _ = td3.update(agent, buf, k_up, 1, hp)
            log = step_log(reward, info)
            log["ended"] = jnp.asarray(term, bool) | jnp.asarray(trunc, bool)
            new = Carry(agent, buf, env_state, flat_obs(obs), key)
            return new, (transition, log)

        c, (transitions, logs) = padded_scan(body, c, start)
        return c, transitions, logs

    def store_one(c: Carry, transitions):
        return c.replace(buffer=replay.add(c.buffer, transitions))

    seeds_update = seed_vmapped_update(td3, config.n_updates or 1)

    def update_all(c: Carry, hp: TD3Params):
        keys = jax.vmap(jax.random.split)(c.key)
        agent, metrics = seeds_update(c.agent, c.buffer, keys[:, 1], hp)
        return c.replace(agent=agent, key=keys[:, 0]), metrics["critic_loss"].mean(1)

    def eval_begin_one(key):
        def episode(k):
            k_reset, k = jax.random.split(k)
            obs, state = env.reset(k_reset, env_params)
            return EvalCarry(state, flat_obs(obs), jnp.zeros(()), jnp.ones((), bool), k)

        return jax.vmap(episode)(jax.random.split(key, config.eval_episodes))

    def eval_one(agent: TD3State, ec: EvalCarry, start):
        def episode(ec: EvalCarry):
            def body(ec: EvalCarry, i):
                key, k_step = jax.random.split(ec.key)
                action = td3.act(agent, ec.obs)
                obs, state, r, term, trunc, info = env.step(
                    k_step, ec.env_state, to_env(action), env_params
                )
                total = ec.total + jnp.where(ec.alive, r, 0.0)
                alive = ec.alive & ~(jnp.asarray(term) | jnp.asarray(trunc))
                log = step_log(r, info)
                log["action"] = action
                return EvalCarry(state, flat_obs(obs), total, alive, key), log

            return padded_scan(body, ec, start)

        return jax.vmap(episode)(ec)

    # -- seed-vmapped, jitted programs ----------------------------------------------
    # The carry is donated, so the buffers are updated in place, not copied.
    init = jax.jit(jax.vmap(init_one, out_axes=axes))
    # Each program that steps the flow runs per shard (per_shard) on a mesh.
    begin = jax.jit(
        per_shard(
            jax.vmap(begin_one, in_axes=(axes,), out_axes=axes), (axes,), axes, mesh
        ),
        donate_argnums=0,
    )

    @partial(jax.jit, static_argnames="mode", donate_argnums=0)
    def act(carry, hp, start, mode):
        in_axes, out_axes = (axes, None, None), (axes, 0, 0)
        fn = jax.vmap(partial(act_one, mode=mode), in_axes=in_axes, out_axes=out_axes)
        return per_shard(fn, in_axes, out_axes, mesh)(carry, hp, start)

    store = jax.jit(
        jax.vmap(store_one, in_axes=(axes, 0), out_axes=axes), donate_argnums=0
    )
    update = jax.jit(update_all, donate_argnums=0)
    evaluate_begin = jax.jit(jax.vmap(eval_begin_one))
    eval_axes = (vmap_axes(), 0, None)
    evaluate = jax.jit(
        per_shard(jax.vmap(eval_one, in_axes=eval_axes), eval_axes, 0, mesh),
        donate_argnums=1,
    )

    def init_sharded(keys):
        if keys.shape[0] != config.n_seeds:
            raise ValueError(
                f"expected {config.n_seeds} seed keys, got {keys.shape[0]}"
            )
        return shard_seeds(init(keys), axes, mesh)

    def evaluate_begin_sharded(keys):
        # Fresh episodes per seed, beside the sharded agent (each process computes
        # them all, from the same keys, and keeps its own seeds).
        return shard_seeds(evaluate_begin(keys), 0, mesh)

    return Trainer(
        env=env,
        env_params=env_params,
        td3_config=td3_config,
        config=config,
        td3=td3,
        mesh=mesh,
        init=init_sharded,
        begin=begin,
        act=act,
        store=store,
        update=update,
        evaluate_begin=evaluate_begin_sharded,
        evaluate=evaluate,
        to_env=to_env,
    )


# -- the host loop --------------------------------------------------------------------


class EpisodeResult(NamedTuple):
    """What one episode produced, on the host, for the entry point's records.

    ``logs``: per-step arrays ``(n_seeds, horizon, ...)`` (``reward``, the log keys,
    ``action``); ``critic_loss``: per seed (NaN before the first update);
    ``evaluation``: ``None`` or a dict with ``return`` ``(n_seeds,)`` and ``logs``
    ``(n_seeds, eval_episodes, horizon, ...)``; ``wall_s``: seconds this episode took.
    """

    episode: int  # 1-based
    logs: dict
    critic_loss: np.ndarray
    evaluation: dict | None
    wall_s: float


def host(x):
    """A host numpy copy of ``x``; an array spread over several processes (multi-host,
    after ``jax.distributed.initialize()``) is first gathered from all of them, so
    every process must call this together."""
    if isinstance(x, jax.Array) and not x.is_fully_addressable:
        from jax.experimental import multihost_utils

        return np.asarray(multihost_utils.process_allgather(x, tiled=True))
    return np.asarray(x)


def host_tree(tree: Any) -> Any:
    """:func:`host` of every leaf of ``tree``; the arrays spread over several
    processes are gathered by one program for the whole tree (one compile and one
    exchange, not one per leaf). Every process must call it together."""
    leaves, treedef = jax.tree.flatten(tree)
    spread = [  # on a mesh: one program replicates them all (the rest: host)
        i
        for i, x in enumerate(leaves)
        if isinstance(x, jax.Array)
        and not x.is_fully_addressable
        and isinstance(x.sharding, NamedSharding)
    ]
    if spread:
        parts = [leaves[i] for i in spread]
        whole = [NamedSharding(x.sharding.mesh, PartitionSpec()) for x in parts]
        gathered = jax.jit(lambda xs: xs, out_shardings=whole)(parts)
        for i, x in zip(spread, gathered, strict=True):
            leaves[i] = x
    return jax.tree.unflatten(treedef, [host(x) for x in leaves])


def _concat_chunks(chunks, horizon):
    """Join per-chunk outputs along the step axis (1) and drop the padding."""
    return jax.tree.map(lambda *xs: jnp.concatenate(xs, axis=1)[:, :horizon], *chunks)


def _check_failure(env, logs, episode, start):
    """Raise the episode's failure, if any step of this chunk failed.

    The environment names its failure with ``failure_error(seed=, episode=, step=,
    t=) -> Exception`` (a solver blow-up, a lost link); otherwise it is an
    :class:`EpisodeFailed`.
    """
    if "failed" not in logs:
        return
    failed = host(logs["failed"])
    if not failed.any():
        return
    seeds, steps = np.nonzero(failed)
    seed, step = int(seeds[0]), int(steps[0])
    t = float(host(logs["time"])[seed, step]) if "time" in logs else None
    explain = getattr(env, "failure_error", None)
    if explain is not None:
        raise explain(seed=seed, episode=episode, step=start + step + 1, t=t)
    where = f" at t = {t:.4g}" if t is not None else ""
    raise EpisodeFailed(
        f"the environment reported a failure in seed {seed}, episode {episode}, step "
        f"{start + step + 1}{where}; the episode was not stored and the last "
        "checkpoint stands",
        seed=seed,
        episode=episode,
        step=start + step + 1,
        t=t,
    )


def run_episode(
    trainer: Trainer,
    carry: Carry,
    hp: TD3Params,
    episode: int,
    on_chunk: Callable | None = None,
    on_phase: Callable[[str], None] | None = None,
):
    """Act for one episode (chunk by chunk), store it and update; the host side.

    ``episode`` is 0-based. ``on_chunk(j, logs)`` follows each acting chunk;
    ``on_phase("updates")`` comes just before the critic updates start (when they
    run), so a progress display can say that the acting is over. Raises
    the environment's failure (see the module docstring) before storing a failed
    episode. Returns
    ``(carry, logs, critic_loss)``.
    """
    cfg = trainer.config
    warm = episode < cfg.warmup_episodes
    ready = trainer.td3_config.ready(int(carry.buffer.size))
    if warm:
        mode = "random"
    elif cfg.online and ready:
        mode = "online"
    else:
        mode = "explore"
    carry = trainer.begin(carry)
    chunks, length = [], cfg.steps_per_call
    for j in range(cfg.n_chunks):
        start = j * length
        carry, transitions, logs = trainer.act(carry, hp, jnp.int32(start), mode=mode)
        _check_failure(trainer.env, logs, episode + 1, start)
        chunks.append((transitions, logs))
        if on_chunk is not None:  # the chunk's real steps, without the padding
            valid = min(length, cfg.horizon - start)
            on_chunk(j, jax.tree.map(lambda x, v=valid: x[:, :v], host_tree(logs)))
    transitions, logs = _concat_chunks(chunks, cfg.horizon)
    logs, action = host_tree((logs, transitions.action))
    logs["action"] = action
    if not cfg.auto_reset and (logs["ended"][:, :-1].any()):
        raise RuntimeError(
            "the environment ended an episode before the horizon of "
            f"{cfg.horizon} steps; episodic training needs fixed-length episodes"
        )
    if mode != "online":  # the online mode stored each transition as it went
        carry = trainer.store(carry, transitions)
    critic_loss = np.full(cfg.n_seeds, np.nan, np.float32)
    if not cfg.online and trainer.td3_config.ready(int(carry.buffer.size)):
        if on_phase is not None:
            on_phase("updates")
        carry, loss = update(trainer, carry, hp)
        critic_loss = host(loss)
    return carry, logs, critic_loss


def update(trainer: Trainer, carry: Carry, hp: TD3Params):
    """The ``n_updates`` critic updates for all seeds, refused before the buffer holds
    one batch (Fan et al.: training starts once the buffer holds a batch)."""
    size = int(carry.buffer.size)
    if not trainer.td3_config.ready(size):
        raise UpdateBeforeReady(
            f"the replay buffer holds {size} transitions, fewer than one batch of "
            f"{trainer.td3_config.batch_size}: no update before it holds a batch"
        )
    if trainer.config.online:
        raise UpdateBeforeReady("the online protocol updates at every step, not here")
    return trainer.update(carry, hp)


def evaluate(
    trainer: Trainer, agent: TD3State, key, on_chunk=None, episode: int = 0
) -> dict:
    """Deterministic policy from fresh episodes, for every seed; ``key`` is one key
    per seed. Returns ``return`` ``(n_seeds,)`` (mean over the evaluation episodes)
    and the per-step ``logs``. A failed step raises, as in training (``episode``
    names the training episode it follows)."""
    cfg = trainer.config
    ec = trainer.evaluate_begin(key)
    chunks = []
    for j in range(cfg.n_chunks):
        ec, logs = trainer.evaluate(agent, ec, jnp.int32(j * cfg.steps_per_call))
        chunks.append(logs)
        if on_chunk is not None:
            on_chunk(j, None)
    logs = jax.tree.map(
        lambda *xs: np.concatenate(xs, axis=2)[:, :, : cfg.horizon],
        *host_tree(chunks),
    )
    for i in range(cfg.eval_episodes):  # a failed evaluation is an error too
        _check_failure(
            trainer.env, jax.tree.map(lambda x, i=i: x[:, i], logs), episode, 0
        )
    return {"return": host(ec.total).mean(axis=1), "logs": logs}


def _modes(trainer: Trainer, first: int, stop: int) -> list[str]:
    """The acting modes that episodes ``first .. stop - 1`` may use."""
    cfg = trainer.config
    modes = ["random"] if first < cfg.warmup_episodes else []
    if stop > cfg.warmup_episodes:
        modes.append("explore")
        if cfg.online:
            modes.append("online")
    return modes


def precompile(
    trainer: Trainer, carry: Carry, hp: TD3Params, *, first=0, stop=1, evaluation=True
) -> None:
    """Compile the acting and evaluation programs before the first real episode.

    For environments with an ``offline()`` context (one that drives something outside
    the program, such as a rig): inside it their steps answer without it, so the
    programs run once on a copy of ``carry`` and are compiled. Without it, the first
    ``act`` after such an environment's reset would compile for seconds while the
    outside world waits on it (a rig's watchdog may abort the run).
    """
    offline = getattr(trainer.env, "offline", None)
    if offline is None:
        return
    with offline():
        c = jax.tree.map(jnp.copy, carry)
        c = trainer.begin(c)
        for mode in _modes(trainer, first, stop):
            c, _, logs = trainer.act(c, hp, jnp.int32(0), mode=mode)
        if evaluation:
            keys = seed_keys(jax.random.PRNGKey(0), trainer.config.n_seeds)
            ec = trainer.evaluate_begin(keys)
            ec, logs = trainer.evaluate(c.agent, ec, jnp.int32(0))
        jax.block_until_ready((c, logs))


def train_loop(
    trainer: Trainer,
    hp: TD3Params,
    state: dict,
    *,
    n_episodes: int,
    eval_every: int | None = None,
    eval_key=None,
    run_dir=None,
    metadata: dict | None = None,
    on_episode: Callable[[dict, EpisodeResult], None] | None = None,
    on_chunk: Callable | None = None,
    on_phase: Callable[[str, int], None] | None = None,
    stop_after: int | None = None,
) -> dict:
    """Train from ``state`` (``{"carry", "episode", "history"}``) to ``n_episodes``.

    After each episode: ``on_episode(state, result)`` fills ``state["history"]`` (the
    entry point's records, numpy arrays kept in the checkpoint) and writes whatever it
    writes; then the whole state goes atomically to ``run_dir``. Evaluation (the
    deterministic policy, ``eval_key`` folded with the episode number) after every
    ``eval_every``-th episode and the last. ``stop_after`` ends early (for tests of
    resume). Returns the final state.

    Progress hooks: ``on_chunk(phase, j, logs)`` after each compiled chunk (``phase``
    ``"train"`` with that chunk's logs, or ``"eval"`` with None);
    ``on_phase(phase, episode)`` (1-based episode) when a phase starts: ``"acting"``
    before an episode's first chunk, ``"updates"`` before its critic updates,
    ``"evaluation"`` before an evaluation.
    """
    if eval_every is not None and eval_every < 1:
        raise ValueError(f"eval_every must be None or >= 1, got {eval_every}")
    stop = n_episodes if stop_after is None else min(n_episodes, stop_after)
    if state["episode"] < stop:
        precompile(
            trainer,
            state["carry"],
            hp,
            first=state["episode"],
            stop=stop,
            evaluation=eval_every is not None,
        )
    while state["episode"] < stop:
        e = state["episode"]
        t0 = time.perf_counter()
        if on_phase is not None:
            on_phase("acting", e + 1)
        carry, logs, loss = run_episode(
            trainer,
            state["carry"],
            hp,
            e,
            on_chunk=None if on_chunk is None else partial(on_chunk, "train"),
            on_phase=None if on_phase is None else partial(_phase_of, on_phase, e + 1),
        )
        evaluation = None
        if eval_every is not None and (
            (e + 1) % eval_every == 0 or e + 1 == n_episodes
        ):
            keys = seed_keys(
                jax.random.fold_in(eval_key, e + 1), trainer.config.n_seeds
            )
            if on_phase is not None:
                on_phase("evaluation", e + 1)
            evaluation = evaluate(
                trainer,
                carry.agent,
                keys,
                on_chunk=None if on_chunk is None else partial(on_chunk, "eval"),
                episode=e + 1,
            )
        result = EpisodeResult(e + 1, logs, loss, evaluation, time.perf_counter() - t0)
        state = {"carry": carry, "episode": e + 1, "history": state["history"]}
        if on_episode is not None:
            on_episode(state, result)
        if run_dir is not None:
            meta = dict(metadata or {}, episode=e + 1)
            if jax.process_count() == 1:
                checkpoint.save(run_dir, state, metadata=meta)
            else:  # every process gathers; the first one writes
                gathered = host_tree(state)
                if jax.process_index() == 0:
                    checkpoint.save(run_dir, gathered, metadata=meta)
    return state


def _phase_of(on_phase, episode, phase):
    return on_phase(phase, episode)


def restore_state(run_dir, template: dict) -> dict:
    """The training state saved by :func:`train_loop` in ``run_dir``, with the
    history as writable numpy arrays (it is filled in place on the host)."""
    state = checkpoint.restore(run_dir, template)
    state["history"] = jax.tree.map(np.array, state["history"])
    return state
