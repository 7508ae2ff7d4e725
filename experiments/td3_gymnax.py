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

All seeds run as one ``jit(vmap)`` program per episode, built by the generic trainer
(``agents.trainer``) with its auto-reset adapter (gymnax resets by itself and reports
the true successor in ``info["final_observation"]``); its host loop gates the first
updates, evaluates the deterministic policy and writes an atomic checkpoint after every
episode (``--out``), from which ``--resume`` continues bit for bit. Seed ``i`` uses
``fold_in(key, i)``, so its run does not depend on how many seeds run beside it.
Actions live in ``[-1, 1]^m`` and are mapped affinely onto the environment's box.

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

import jax
import numpy as np

from agents import checkpoint
from agents.td3 import TD3Config, TD3Params, seed_keys
from agents.trainer import TrainConfig, make_trainer, restore_state, train_loop

PROTOCOLS = {
    # protocol: (learning rate, batch, updates per episode or None = one per step)
    "online": {"lr": 3e-4, "batch": 256, "warmup_episodes": 5, "updates": None},
    "episodic": {"lr": 1e-4, "batch": 512, "warmup_episodes": 0, "updates": 1000},
}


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


def make_gymnax_trainer(env, env_params, config: TD3Config, settings: dict):
    """The generic trainer with the auto-reset adapter, for this protocol."""
    train_config = TrainConfig(
        horizon=settings["horizon"],
        n_seeds=settings["seeds"],
        n_updates=settings["updates"],
        warmup_episodes=settings["warmup_episodes"],
        eval_episodes=settings["eval_episodes"],
        auto_reset=True,
    )
    return make_trainer(env, env_params, config, train_config)


def run(args: argparse.Namespace) -> dict:
    """Train, evaluate, write the plot/JSON/checkpoints; return the results dict."""
    env, env_params = make_env(args.env, args.max_steps)
    config, hp, settings = settings_from_args(args, env, env_params)
    trainer = make_gymnax_trainer(env, env_params, config, settings)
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
        state = restore_state(args.out, state)
    if args.out is not None:
        args.out.mkdir(parents=True, exist_ok=True)
        (args.out / "settings.json").write_text(json.dumps(settings, indent=2))

    progress = _progress(n_ep, state["episode"], args.no_progress)

    def on_episode(state, result):
        e, history = result.episode - 1, state["history"]
        history["train_return"][e] = result.logs["reward"].sum(axis=1)
        if result.evaluation is not None:
            history["eval_return"][e] = result.evaluation["return"]
        progress(history, e)

    t0 = time.perf_counter()
    state = train_loop(
        trainer,
        hp,
        state,
        n_episodes=n_ep,
        eval_every=args.eval_every,
        eval_key=eval_key,
        run_dir=args.out,
        metadata={"settings": settings},
        on_episode=on_episode,
        stop_after=args.stop_after,
    )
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
    from experiments.plots import pyplot

    plt = pyplot()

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


def check_args(parser: argparse.ArgumentParser, args: argparse.Namespace) -> None:
    """One clear line and exit status 2 for out-of-range options, before any work."""
    at_least = {
        "seeds": 1, "episodes": 1, "eval_every": 1, "eval_episodes": 1,
        "max_steps": 1, "updates": 1, "batch": 1, "capacity": 1,
        "warmup_episodes": 0, "stop_after": 1,
    }  # fmt: skip
    for name, low in at_least.items():
        value = getattr(args, name)
        if value is not None and value < low:
            parser.error(f"--{name.replace('_', '-')} must be >= {low}, got {value}")
    if any(w < 1 for w in args.hidden):
        parser.error(f"--hidden sizes must be >= 1, got {args.hidden}")
    positive = ("lr", "tau")
    for name in positive:
        value = getattr(args, name)
        if value is not None and not (np.isfinite(value) and value > 0):
            parser.error(f"--{name} must be a finite number > 0, got {value}")
    if not (0 <= args.gamma <= 1):
        parser.error(f"--gamma must be in [0, 1], got {args.gamma}")
    for name in ("explore_std", "target_noise", "noise_clip"):
        value = getattr(args, name)
        if not (np.isfinite(value) and value >= 0):
            parser.error(f"--{name.replace('_', '-')} must be >= 0, got {value}")


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    check_args(parser, args)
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
