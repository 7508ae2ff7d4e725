"""Train the pure-JAX TD3 on a gymnax 1.0 environment, many seeds in one program.

    python -m experiments.td3_gymnax --env Pendulum-v1 --seeds 5 --protocol online \\
        --episodes 50 --json runs/pendulum_online.json --out runs/pendulum_online

An external check of ``agents/`` (issue 4): the agent of Fujimoto et al. (2018) on a
standard task, under two protocols.

* ``online``: the usual TD3 schedule for such tasks; uniform random actions for a
  few warm-up episodes, then one critic update per environment step (actor and
  targets every second one), lr 3e-4, batch 256.
* ``episodic``: the protocol of Fan et al. (arXiv 2003.03419, Sec. 2.2): act for a
  whole episode with the current policy plus N(0, 0.1^2) noise, then 1000 critic
  updates; lr 1e-4, batch 512; no update until the buffer holds one batch.

All seeds run as one ``jit(vmap)`` program per episode; the host loop over episodes
draws the progress bar, gates the first updates, evaluates the deterministic policy
and writes an atomic checkpoint after every episode (``--out``), from which
``--resume`` continues bit for bit. Seed ``i`` uses ``fold_in(key, i)``, so its run
does not depend on how many seeds run beside it. Actions live in ``[-1, 1]^m`` and
are mapped affinely onto the environment's box.

The replay buffer holds every transition of the run by default (``--capacity``
defaults to episodes x episode length), which for runs shorter than 10^6 steps is
the same as Fan et al.'s 10^6 buffer: it never wraps.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import pathlib
import sys
import time
from functools import partial
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from agents import buffer as replay
from agents import checkpoint
from agents.td3 import TD3Config, TD3Params, TD3State, make_td3, seed_keys, vmap_axes

PROTOCOLS = {
    # protocol: (learning rate, batch, updates per episode or None = one per step)
    "online": {"lr": 3e-4, "batch": 256, "warmup_episodes": 5, "updates": None},
    "episodic": {"lr": 1e-4, "batch": 512, "warmup_episodes": 0, "updates": 1000},
}


@struct.dataclass
class Carry:
    """Per-seed training state carried from episode to episode."""

    agent: TD3State
    buffer: replay.ReplayBuffer
    env_state: Any
    obs: jax.Array
    key: jax.Array


def carry_axes() -> Carry:
    """vmap axes: everything per seed except the shared counters (see vmap_axes)."""
    return Carry(vmap_axes(), replay.vmap_axes(), 0, 0, 0)


class Trainer:
    """Builds the jitted, seed-vmapped pieces for one environment and protocol."""

    def __init__(self, env, env_params, config: TD3Config, n_seeds: int):
        self.env, self.env_params, self.config = env, env_params, config
        self.n_seeds = n_seeds
        self.td3 = make_td3(config)
        space = env.action_space(env_params)
        low = jnp.broadcast_to(jnp.asarray(space.low, jnp.float32), space.shape)
        high = jnp.broadcast_to(jnp.asarray(space.high, jnp.float32), space.shape)
        self.low, self.high = low, high
        self.horizon = int(env_params.max_steps_in_episode)
        axes = carry_axes()
        # One program per piece, vmapped over seeds; the carry is donated so that
        # the replay buffer is updated in place rather than copied every episode.
        self.init = jax.jit(jax.vmap(self._init, out_axes=axes))

        @partial(jax.jit, static_argnames=("mode",), donate_argnums=0)
        def collect(carry, hp, mode):
            fn = jax.vmap(
                partial(self._collect, mode=mode),
                in_axes=(axes, None),
                out_axes=(axes, 0),
            )
            return fn(carry, hp)

        @partial(jax.jit, static_argnames=("n_updates",), donate_argnums=0)
        def train(carry, hp, n_updates):
            fn = jax.vmap(
                partial(self._train, n_updates=n_updates),
                in_axes=(axes, None),
                out_axes=(axes, 0),
            )
            return fn(carry, hp)

        @partial(jax.jit, static_argnames=("n_episodes",))
        def evaluate(agent, keys, n_episodes):
            fn = jax.vmap(
                partial(self._evaluate, n_episodes=n_episodes),
                in_axes=(vmap_axes(), 0),
            )
            return fn(agent, keys)

        self.collect, self.train, self.evaluate = collect, train, evaluate

    def to_env(self, action: jax.Array) -> jax.Array:
        """Map the unit box onto the environment's action box."""
        return self.low + 0.5 * (action + 1.0) * (self.high - self.low)

    def _init(self, key: jax.Array) -> Carry:
        k_agent, k_env, key = jax.random.split(key, 3)
        obs_dim, act_dim = self.config.obs_dim, self.config.action_dim
        obs, env_state = self.env.reset(k_env, self.env_params)
        return Carry(
            agent=self.td3.init(k_agent),
            buffer=replay.init(self.config.capacity, obs_dim, act_dim),
            env_state=env_state,
            obs=jnp.asarray(obs, jnp.float32).reshape(obs_dim),
            key=key,
        )

    def _collect(self, carry: Carry, hp: TD3Params, mode: str):
        """One episode length of env steps; ``mode`` is ``random`` (warm-up),
        ``explore`` (act only; the episodic protocol) or ``online`` (one update
        per step). Returns the carry and the summed reward.
        """
        td3, env, env_params = self.td3, self.env, self.env_params

        def step(c: Carry, _):
            key, k_act, k_env, k_up = jax.random.split(c.key, 4)
            if mode == "random":
                action = jax.random.uniform(
                    k_act, (self.config.action_dim,), minval=-1.0, maxval=1.0
                )
            else:
                action = td3.explore(c.agent, c.obs, k_act, hp)
            obs, env_state, reward, term, trunc, info = env.step(
                k_env, c.env_state, self.to_env(action), env_params
            )
            # gymnax auto-resets: the true successor is info["final_observation"].
            transition = replay.Transition(
                obs=c.obs,
                action=action,
                reward=jnp.asarray(reward, jnp.float32),
                next_obs=jnp.asarray(info["final_observation"], jnp.float32),
                terminated=jnp.asarray(term, bool),
                truncated=jnp.asarray(trunc, bool),
            )
            buf = replay.add(c.buffer, jax.tree.map(lambda x: x[None], transition))
            agent = c.agent
            if mode == "online":
                agent, _ = td3.update(agent, buf, k_up, 1, hp)
            new = Carry(agent, buf, env_state, jnp.asarray(obs, jnp.float32), key)
            return new, transition.reward

        carry, rewards = jax.lax.scan(step, carry, None, length=self.horizon)
        return carry, rewards.sum()

    def _train(self, carry: Carry, hp: TD3Params, n_updates: int):
        key, k_up = jax.random.split(carry.key)
        agent, metrics = self.td3.update(carry.agent, carry.buffer, k_up, n_updates, hp)
        return carry.replace(agent=agent, key=key), metrics["critic_loss"].mean()

    def _evaluate(self, agent: TD3State, key: jax.Array, n_episodes: int):
        """Mean undiscounted return of the deterministic policy ``pi(s)`` over
        ``n_episodes`` fresh episodes (rewards after the first end are masked)."""
        env, env_params = self.env, self.env_params

        def episode(k):
            k_reset, k_steps = jax.random.split(k)
            obs, state = env.reset(k_reset, env_params)

            def step(c, k_step):
                obs, state, total, alive = c
                a = self.td3.act(agent, jnp.asarray(obs, jnp.float32).reshape(-1))
                obs, state, r, term, trunc, _ = env.step(
                    k_step, state, self.to_env(a), env_params
                )
                total = total + jnp.where(alive, r, 0.0)
                alive = alive & ~(term | trunc)
                return (obs, state, total, alive), None

            init = (obs, state, jnp.zeros(()), jnp.ones((), bool))
            keys = jax.random.split(k_steps, self.horizon)
            (_, _, total, _), _ = jax.lax.scan(step, init, keys)
            return total

        return jax.vmap(episode)(jax.random.split(key, n_episodes)).mean()


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m experiments.td3_gymnax",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--env", default="Pendulum-v1", help="gymnax environment id")
    p.add_argument("--seeds", type=int, default=5)
    p.add_argument("--seed", type=int, default=0, help="base key; seed i: fold_in")
    p.add_argument("--protocol", choices=sorted(PROTOCOLS), default="online")
    p.add_argument("--episodes", type=int, default=50)
    p.add_argument("--lr", type=float, help="default: 3e-4 online, 1e-4 episodic")
    p.add_argument("--batch", type=int, help="default: 256 online, 512 episodic")
    p.add_argument("--hidden", type=int, nargs="+", default=[256, 256])
    p.add_argument("--warmup-episodes", type=int, help="random-action episodes")
    p.add_argument("--updates", type=int, help="episodic: updates per episode")
    p.add_argument("--gamma", type=float, default=0.99)
    p.add_argument("--tau", type=float, default=0.005)
    p.add_argument("--explore-std", type=float, default=0.1)
    p.add_argument("--target-noise", type=float, default=0.2)
    p.add_argument("--noise-clip", type=float, default=0.5)
    p.add_argument("--capacity", type=int, help="default: every step of the run")
    p.add_argument("--eval-every", type=int, default=5, help="episodes between evals")
    p.add_argument("--eval-episodes", type=int, default=10)
    p.add_argument("--max-steps", type=int, help="override the episode length")
    p.add_argument("--json", type=pathlib.Path, help="write the results here")
    p.add_argument("--out", type=pathlib.Path, help="run folder (checkpoint, plot)")
    p.add_argument("--resume", action="store_true", help="continue from --out")
    p.add_argument(
        "--stop-after", type=int, help="stop after this many episodes (then resume)"
    )
    p.add_argument("--no-progress", action="store_true")
    return p


def settings_from_args(args: argparse.Namespace, env, env_params):
    """Fill the protocol defaults; return (TD3Config, TD3Params, settings dict)."""
    proto = PROTOCOLS[args.protocol]
    s = {
        "env": args.env,
        "protocol": args.protocol,
        "seeds": args.seeds,
        "seed": args.seed,
        "episodes": args.episodes,
        "lr": args.lr if args.lr is not None else proto["lr"],
        "batch": args.batch if args.batch is not None else proto["batch"],
        "warmup_episodes": (
            args.warmup_episodes
            if args.warmup_episodes is not None
            else proto["warmup_episodes"]
        ),
        "updates": args.updates if args.updates is not None else proto["updates"],
        "hidden": list(args.hidden),
        "eval_every": args.eval_every,
        "eval_episodes": args.eval_episodes,
        "horizon": int(env_params.max_steps_in_episode),
    }
    if args.protocol == "online":
        s["updates"] = None
    capacity = args.capacity or min(10**6, args.episodes * s["horizon"])
    s["capacity"] = max(capacity, s["batch"])
    config = TD3Config(
        obs_dim=int(np.prod(env.observation_space(env_params).shape)),
        action_dim=int(np.prod(env.action_space(env_params).shape)),
        hidden=tuple(args.hidden),
        batch_size=s["batch"],
        capacity=s["capacity"],
    )
    hp = TD3Params(
        learning_rate=s["lr"],
        gamma=args.gamma,
        tau=args.tau,
        target_noise=args.target_noise,
        noise_clip=args.noise_clip,
        explore_std=args.explore_std,
    )
    s["td3_config"] = dataclasses.asdict(config)
    s["td3_params"] = {f.name: getattr(hp, f.name) for f in dataclasses.fields(hp)}
    return config, hp, s


def make_env(name: str, max_steps: int | None = None):
    import gymnax

    env, env_params = gymnax.make(name)
    if max_steps is not None:
        env_params = env_params.replace(max_steps_in_episode=max_steps)
    return env, env_params


def _history_template(n_episodes: int, n_seeds: int) -> dict:
    nan = np.full((n_episodes, n_seeds), np.nan, np.float32)
    return {"train_return": nan.copy(), "eval_return": nan.copy()}


def run(args: argparse.Namespace) -> dict:
    """Train, evaluate, write the plot/JSON/checkpoints; return the results dict."""
    env, env_params = make_env(args.env, args.max_steps)
    config, hp, settings = settings_from_args(args, env, env_params)
    trainer = Trainer(env, env_params, config, args.seeds)
    n_ep = args.episodes
    base = jax.random.PRNGKey(args.seed)
    train_key, eval_key = jax.random.fold_in(base, 0), jax.random.fold_in(base, 1)

    state = {
        "carry": trainer.init(seed_keys(train_key, args.seeds)),
        "episode": 0,
        "history": _history_template(n_ep, args.seeds),
    }
    if args.resume:
        if args.out is None or not checkpoint.exists(args.out):
            raise SystemExit(f"--resume: no checkpoint in {args.out}")
        saved = checkpoint.read_metadata(args.out).get("settings", {})
        same = ("env", "protocol", "seeds", "seed", "episodes", "td3_config")
        for k in (*same, "td3_params"):
            if json.loads(json.dumps(saved.get(k))) != json.loads(
                json.dumps(settings[k])
            ):
                raise SystemExit(f"--resume: setting {k!r} differs from the run's")
        state = checkpoint.restore(args.out, state)
        # The history is filled in place on the host: writable numpy copies.
        state["history"] = {k: np.array(v) for k, v in state["history"].items()}
    if args.out is not None:
        args.out.mkdir(parents=True, exist_ok=True)
        (args.out / "settings.json").write_text(json.dumps(settings, indent=2))

    def evaluate(carry, episode):
        keys = seed_keys(jax.random.fold_in(eval_key, episode), args.seeds)
        return np.asarray(
            trainer.evaluate(carry.agent, keys, n_episodes=args.eval_episodes)
        )

    progress = _progress(n_ep, state["episode"], args.no_progress)
    t0 = time.perf_counter()
    stop = n_ep if args.stop_after is None else min(n_ep, args.stop_after)
    while state["episode"] < stop:
        e, carry = state["episode"], state["carry"]
        warm = e < settings["warmup_episodes"]
        # The warm-up gate, on the host: the buffer size is the same for every
        # seed, so no lax.cond inside the vmapped program (Fan et al.: train once
        # the buffer holds one batch).
        ready = config.ready(int(carry.buffer.size))
        if args.protocol == "online":
            mode = "random" if warm else ("online" if ready else "explore")
            carry, ret = trainer.collect(carry, hp, mode=mode)
        else:
            mode = "random" if warm else "explore"
            carry, ret = trainer.collect(carry, hp, mode=mode)
            if config.ready(int(carry.buffer.size)):
                carry, _ = trainer.train(carry, hp, n_updates=settings["updates"])
        history = state["history"]
        history["train_return"][e] = np.asarray(ret)
        if (e + 1) % args.eval_every == 0 or e + 1 == n_ep:
            history["eval_return"][e] = evaluate(carry, e + 1)
        state = {"carry": carry, "episode": e + 1, "history": history}
        if args.out is not None:
            checkpoint.save(
                args.out, state, metadata={"episode": e + 1, "settings": settings}
            )
        progress(history, e)
    wall = time.perf_counter() - t0

    # The last evaluation so far (the final one unless stopped early).
    evals = state["history"]["eval_return"][: state["episode"]]
    done = ~np.isnan(evals).any(axis=1)
    final = evals[done][-1] if done.any() else np.full(args.seeds, np.nan)
    results = _summarise(settings, state["history"], final, wall)
    if args.out is not None:
        results["plot"] = str(plot_curves(results, args.out / "learning_curve.png"))
    if args.json is not None:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(results, indent=2))
    return results


def _summarise(settings, history, final, wall) -> dict:
    eval_rows = [
        (e + 1, row.tolist())
        for e, row in enumerate(history["eval_return"])
        if not np.isnan(row).any()
    ]
    return {
        "settings": settings,
        "machine": f"{jax.devices()[0].platform}, jax {jax.__version__}",
        "wall_s_this_invocation": wall,
        "train_return": history["train_return"].tolist(),
        "eval_episodes": [e for e, _ in eval_rows],
        "eval_return": [r for _, r in eval_rows],
        "final_eval_per_seed": final.tolist(),
        "final_eval_mean": float(np.mean(final)),
        "final_eval_std": float(np.std(final)),
        "final_eval_min": float(np.min(final)),
    }


def _progress(total: int, start: int, disabled: bool):
    try:
        from tqdm import tqdm
    except ImportError:  # tqdm is a dependency, but a bar is not essential
        tqdm = None
    bar = None if (disabled or tqdm is None) else tqdm(total=total, initial=start)

    def update(history, e):
        if bar is None:
            return
        postfix = {"train": f"{np.mean(history['train_return'][e]):.0f}"}
        row = history["eval_return"][e]
        if not np.isnan(row).any():
            postfix["eval"] = f"{np.mean(row):.0f}"
        bar.set_postfix(postfix)
        bar.update(1)
        if e + 1 == total:
            bar.close()

    return update


def plot_curves(results: dict, path: pathlib.Path) -> pathlib.Path:
    """Deterministic evaluation return per seed and its mean, against episodes."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    s = results["settings"]
    episodes = np.asarray(results["eval_episodes"])
    evals = np.asarray(results["eval_return"])
    train = np.asarray(results["train_return"])
    fig, ax = plt.subplots(figsize=(7, 4.2))
    ax.plot(
        np.arange(1, len(train) + 1),
        train.mean(axis=1),
        color="0.6",
        lw=1,
        label="training return (mean over seeds)",
    )
    if len(episodes):
        ax.plot(episodes, evals, color="C0", lw=0.8, alpha=0.4)
        ax.plot(
            episodes,
            evals.mean(axis=1),
            "o-",
            color="C0",
            label=f"deterministic eval (mean of {s['seeds']} seeds)",
        )
    if s["warmup_episodes"]:
        ax.axvspan(0, s["warmup_episodes"], color="0.9", label="random warm-up")
    ax.axhline(-200, color="k", ls=":", lw=0.8, label="target -200")
    ax.set_xlabel("episode")
    ax.set_ylabel("return")
    ax.set_title(
        f"TD3 on {s['env']}, {s['protocol']} protocol "
        f"(lr {s['lr']:g}, batch {s['batch']})"
    )
    ax.legend(loc="lower right", fontsize=8)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120, bbox_inches="tight")
    plt.close(fig)
    return path


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if args.seeds < 1 or args.episodes < 1:
        raise SystemExit("--seeds and --episodes must be positive")
    results = run(args)
    per_seed = ", ".join(f"{x:.1f}" for x in results["final_eval_per_seed"])
    print(
        f"{args.env} {args.protocol}: final deterministic eval "
        f"mean {results['final_eval_mean']:.1f} ± {results['final_eval_std']:.1f} "
        f"(min {results['final_eval_min']:.1f}); per seed [{per_seed}]"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
