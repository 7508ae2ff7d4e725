"""Train the pure-JAX TD3 on a gymnax 1.0 environment, many seeds in one program.

    python -m experiments.td3_gymnax --env Pendulum-v1 --seeds 5 --protocol online \\
        --episodes 50 --run-dir runs/td3_pendulum_online --json runs/pendulum.json
    python -m experiments.td3_gymnax --resume runs/td3_pendulum_online

An external check of ``agents/`` (issue 4): the agent of Fujimoto et al. (2018) on a
standard task, under two protocols.

* ``online``: the usual TD3 schedule for such tasks; uniform random actions for a
  few warm-up episodes, then one critic update per environment step (actor and
  targets every second one), lr 3e-4, batch 256.
* ``episodic``: the protocol of Fan et al. (arXiv 2003.03419, Sec. 2.2): act for a
  whole episode with the current policy plus N(0, 0.1^2) noise, then ``--updates``
  (1000) critic updates; lr 1e-4, batch 512; no update until the buffer holds one
  batch.

All seeds run as one ``jit(vmap)`` program per episode, built by the generic trainer
(``agents.trainer``) with its auto-reset adapter (gymnax resets by itself and reports
the true successor in ``info["final_observation"]``); its host loop gates the first
updates and evaluates the deterministic policy. The run folder (the one run protocol,
``agents.runfolder``: ``--run-dir DIR`` a new, absent or empty folder) holds the
manifest ``config.json``, the checkpoint of every episode, ``summary.json`` and
``learning_curve.png``; ``--resume DIR`` continues the run bit for bit (options typed
beside it must equal the stored ones; a finished run only has its figure and summary
rewritten). Seed ``i`` uses ``fold_in(key, i)``, so its run does not depend on how
many seeds run beside it. Actions live in ``[-1, 1]^m`` and are mapped affinely onto
the environment's box (TD3 needs a box: ``--env`` offers the gymnax environments with
one).

The replay buffer holds every transition of the run by default (``--capacity``
defaults to episodes x episode length), which for runs shorter than 10^6 steps is
the same as Fan et al.'s 10^6 buffer: it never wraps. Before anything is computed a
batch the run can never fill and a number of seeds whose buffers and networks would
not fit in this machine's memory are refused with the numbers.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import pathlib
import sys
import time

import numpy as np

from agents import checkpoint, runfolder
from agents.settings import SettingsBase, SettingsError, require
from agents.td3 import TD3Config, TD3Params, seed_keys
from agents.trainer import TrainConfig, make_trainer, restore_state, train_loop
from experiments import cli
from experiments.plots import pyplot
from jaxflow import files, paper, validate

COMMAND = "experiments.td3_gymnax"
PROTOCOLS = {
    # protocol: (learning rate, batch, updates per episode or None = one per step)
    "online": {"lr": 3e-4, "batch": 256, "warmup_episodes": 5, "updates": None},
    "episodic": {
        "lr": paper.LEARNING_RATE,
        "batch": paper.BATCH_SIZE,
        "warmup_episodes": 0,
        "updates": paper.UPDATES_PER_EPISODE,
    },
}
#: The gymnax 1.0 environments with a box action space (TD3 acts in a box; the
#: others, CartPole, MinAtar, bsuite, ..., have discrete actions).
ENVS = (
    "Pendulum-v1",
    "MountainCarContinuous-v0",
    "PointRobot-misc",
    "Reacher-misc",
    "Swimmer-misc",
)
CHECKPOINT_FILES = ("checkpoint.msgpack",)


@dataclasses.dataclass(frozen=True)
class GymnaxSettings(SettingsBase):
    """Every option of a run; None: the protocol's default (``PROTOCOLS``), the
    environment's episode length (``max_steps``), every step of the run
    (``capacity``, at most 10^6)."""

    env: str = "Pendulum-v1"
    protocol: str = "online"
    seeds: int = 5
    seed: int = 0
    episodes: int = 50
    lr: float | None = None
    batch: int | None = None
    hidden: tuple[int, ...] = paper.HIDDEN
    warmup_episodes: int | None = None
    updates: int | None = None
    gamma: float = paper.GAMMA
    tau: float = paper.TAU
    explore_std: float = paper.EXPLORE_STD
    target_noise: float = paper.TARGET_NOISE
    noise_clip: float = paper.NOISE_CLIP
    capacity: int | None = None
    eval_every: int = 5
    eval_episodes: int = 10
    max_steps: int | None = None

    def check(self) -> None:
        validate.choice("env", self.env, ENVS, error=SettingsError)
        validate.choice("protocol", self.protocol, tuple(PROTOCOLS),
                        error=SettingsError)
        for name in ("seeds", "episodes", "eval_every", "eval_episodes"):
            validate.integer(name, getattr(self, name), minimum=1, error=SettingsError)
        for name in ("batch", "updates", "capacity", "max_steps"):
            if getattr(self, name) is not None:
                validate.integer(name, getattr(self, name), minimum=1,
                                 error=SettingsError)
        validate.integer("seed", self.seed, minimum=0, error=SettingsError)
        if self.warmup_episodes is not None:
            validate.integer("warmup_episodes", self.warmup_episodes, minimum=0,
                             error=SettingsError)
        if not self.hidden or any(w < 1 for w in self.hidden):
            raise SettingsError(
                f"hidden must be one or more layer sizes >= 1, got {list(self.hidden)}")
        if self.lr is not None:
            validate.number("lr", self.lr, low=0, low_open=True, error=SettingsError)
        validate.number("gamma", self.gamma, low=0, high=1, error=SettingsError)
        validate.number("tau", self.tau, low=0, low_open=True, high=1,
                        error=SettingsError)
        for name in ("explore_std", "target_noise", "noise_clip"):
            validate.number(name, getattr(self, name), low=0, error=SettingsError)
        if self.protocol == "online" and self.updates is not None:
            raise SettingsError(
                "updates is an option of the episodic protocol (online: one update "
                f"per environment step), got {self.updates}")

    def resolved(self, horizon: int) -> dict:
        """The protocol's defaults filled in for episodes of ``horizon`` steps, and
        the run's own checks: a batch the buffer can never hold is refused."""
        proto = PROTOCOLS[self.protocol]
        s = {
            "env": self.env,
            "protocol": self.protocol,
            "seeds": self.seeds,
            "seed": self.seed,
            "episodes": self.episodes,
            "lr": proto["lr"] if self.lr is None else self.lr,
            "batch": proto["batch"] if self.batch is None else self.batch,
            "warmup_episodes": (proto["warmup_episodes"] if self.warmup_episodes
                                is None else self.warmup_episodes),
            "updates": proto["updates"] if self.updates is None else self.updates,
            "hidden": list(self.hidden),
            "eval_every": self.eval_every,
            "eval_episodes": self.eval_episodes,
            "horizon": int(horizon),
        }
        transitions = self.episodes * s["horizon"]
        if s["batch"] > transitions:
            raise SettingsError(
                f"batch {s['batch']} is more than the {transitions} transitions the "
                f"run ever stores per seed ({self.episodes} episodes x {s['horizon']} "
                "steps): no update would ever run; lower --batch or run more episodes")
        capacity = self.capacity or min(10**6, transitions)
        if s["batch"] > capacity:
            raise SettingsError(
                f"batch {s['batch']} is more than the replay buffer's capacity "
                f"{capacity}: it can never hold one batch")
        s["capacity"] = capacity
        return s


def build_parser() -> argparse.ArgumentParser:
    p = cli.make_parser("python -m experiments.td3_gymnax", __doc__)
    count = cli.positive_int
    g = p.add_argument_group("task")
    g.add_argument("--env", choices=ENVS, default="Pendulum-v1",
                   help="gymnax environment (those with a box action space)")
    g.add_argument("--max-steps", type=count, default=None,
                   help="override the episode length (default: the environment's)")
    g = p.add_argument_group("learning")
    g.add_argument("--protocol", choices=sorted(PROTOCOLS), default="online",
                   help="online: an update per step; episodic: Fan et al.'s")
    g.add_argument("--seeds", type=count, default=5, help="seeds trained at once")
    g.add_argument("--seed", type=cli.nonnegative_int, default=0,
                   help="base key; seed i: fold_in (default 0)")
    g.add_argument("--episodes", type=count, default=50, help="training episodes")
    g.add_argument("--lr", type=cli.number(0, low_open=True), default=None,
                   help="learning rate (default: 3e-4 online, 1e-4 episodic)")
    g.add_argument("--batch", type=count, default=None,
                   help="batch per update (default: 256 online, 512 episodic)")
    g.add_argument("--hidden", type=cli.positive_int, nargs="+",
                   default=list(paper.HIDDEN),
                   metavar="WIDTH", help="hidden layer widths")
    g.add_argument("--warmup-episodes", type=cli.nonnegative_int, default=None,
                   help="random-action episodes first (default: 5 online, 0 "
                   "episodic)")
    g.add_argument("--updates", type=count, default=None,
                   help="episodic: critic updates per episode (default 1000)")
    g.add_argument("--gamma", type=cli.number(0, low_open=False, high=1),
                   default=paper.GAMMA,
                   help="discount factor")
    g.add_argument("--tau", type=cli.number(0, low_open=True, high=1),
                   default=paper.TAU,
                   help="target network step")
    g.add_argument("--explore-std", type=cli.number(0, low_open=False),
                   default=paper.EXPLORE_STD,
                   help="std of the exploration noise")
    g.add_argument("--target-noise", type=cli.number(0, low_open=False),
                   default=paper.TARGET_NOISE,
                   help="std of the target policy's smoothing noise")
    g.add_argument("--noise-clip", type=cli.number(0, low_open=False),
                   default=paper.NOISE_CLIP,
                   help="clip of the smoothing noise")
    g.add_argument("--capacity", type=count, default=None,
                   help="replay buffer size (default: every step of the run, <= 1e6)")
    g.add_argument("--eval-every", type=count, default=5, help="episodes between evals")
    g.add_argument("--eval-episodes", type=count, default=10,
                   help="episodes per deterministic evaluation")
    cli.add_run_arguments(p, run_dir_default="runs/td3-<env>-<protocol>-<time>")
    p.add_argument("--stop-after", type=count, default=None,
                   help="stop after this many episodes (then --resume DIR)")
    return p


def build_settings(args: argparse.Namespace) -> GymnaxSettings:
    return GymnaxSettings(
        env=args.env, protocol=args.protocol, seeds=args.seeds, seed=args.seed,
        episodes=args.episodes, lr=args.lr, batch=args.batch,
        hidden=tuple(args.hidden), warmup_episodes=args.warmup_episodes,
        updates=args.updates, gamma=args.gamma, tau=args.tau,
        explore_std=args.explore_std, target_noise=args.target_noise,
        noise_clip=args.noise_clip, capacity=args.capacity,
        eval_every=args.eval_every, eval_episodes=args.eval_episodes,
        max_steps=args.max_steps)


def make_env(name: str, max_steps: int | None = None):
    import gymnax

    env, env_params = gymnax.make(name)
    if max_steps is not None:
        env_params = env_params.replace(max_steps_in_episode=max_steps)
    return env, env_params


def configs(env, env_params, s: dict):
    """``TD3Config`` and ``TD3Params`` of the resolved settings ``s`` (which get
    their dicts, ``td3_config`` and ``td3_params``)."""
    config = TD3Config(
        obs_dim=int(np.prod(env.observation_space(env_params).shape)),
        action_dim=int(np.prod(env.action_space(env_params).shape)),
        hidden=tuple(s["hidden"]),
        batch_size=s["batch"],
        capacity=s["capacity"],
    )
    hp = TD3Params(
        learning_rate=s["lr"],
        gamma=s["gamma"],
        tau=s["tau"],
        target_noise=s["target_noise"],
        noise_clip=s["noise_clip"],
        explore_std=s["explore_std"],
    )
    s["td3_config"] = dataclasses.asdict(config)
    s["td3_params"] = {f.name: getattr(hp, f.name) for f in dataclasses.fields(hp)}
    return config, hp


def prepare_run(settings: GymnaxSettings):
    """The environment and the resolved settings (protocol defaults, horizon,
    capacity, the TD3 configs); a batch the run can never fill is refused and the
    memory of every seed's buffer and networks checked, before anything is
    computed."""
    env, env_params = make_env(settings.env, settings.max_steps)
    s = settings.resolved(int(env_params.max_steps_in_episode))
    s.update(gamma=settings.gamma, tau=settings.tau,
             target_noise=settings.target_noise, noise_clip=settings.noise_clip,
             explore_std=settings.explore_std)
    config, hp = configs(env, env_params, s)
    check_memory(config, s)
    return env, env_params, config, hp, s


def _mlp(sizes) -> int:
    return sum((a + 1) * b for a, b in zip(sizes[:-1], sizes[1:], strict=True))


def memory_per_seed(config, batch: int) -> dict:
    """Bytes per seed: the replay buffer (float32 obs, action, reward, next obs and
    two flags per slot), the networks (actor and twin critic, each with its target
    and Adam's two moments) and one update's activations (forward and back)."""
    obs, act, hidden = config.obs_dim, config.action_dim, list(config.hidden)
    buffer = config.capacity * (4 * (2 * obs + act + 1) + 2)
    weights = _mlp([obs, *hidden, act]) + 2 * _mlp([obs + act, *hidden, 1])
    networks = 4 * 4 * weights
    update = 4 * 2 * batch * 3 * (obs + act + sum(hidden) + 1)
    return {"buffer": buffer, "networks": networks, "update": update}


def check_memory(config, s: dict) -> None:
    parts = memory_per_seed(config, s["batch"])
    mib = {k: v / 2**20 for k, v in parts.items()}
    runfolder.check_memory(
        s["seeds"] * sum(parts.values()),
        f"{s['seeds']} seeds x (replay buffer {mib['buffer']:.2f} MiB + networks "
        f"{mib['networks']:.2f} MiB + an update's batch {mib['update']:.2f} MiB)")


def make_gymnax_trainer(env, env_params, config, settings: dict):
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


def _history_template(n_episodes: int, n_seeds: int) -> dict:
    nan = np.full((n_episodes, n_seeds), np.nan, np.float32)
    return {"train_return": nan.copy(), "eval_return": nan.copy()}


def run(settings: GymnaxSettings, run_dir, *, resume: bool = False,
        stop_after: int | None = None, progress: bool = True) -> dict:
    """Train into ``run_dir`` as ``settings`` say (Python API of the command); with
    ``resume`` the folder's run continues from its checkpoint. Returns the results
    dict."""
    require(settings, GymnaxSettings, "run(): settings")
    if run_dir is None or isinstance(run_dir, bool) or not isinstance(
        run_dir, str | pathlib.PurePath
    ):
        raise SettingsError(
            f"run(): run_dir must be a folder path (str or pathlib.Path), got "
            f"{type(run_dir).__name__}")
    if stop_after is not None:
        validate.integer("stop_after", stop_after, minimum=1, error=SettingsError)
    prepared = prepare_run(settings)
    if resume:
        stored = runfolder.open_resume(run_dir, COMMAND)
        runfolder.check_settings_match(stored, settings.to_dict())
        check_stored(stored)
        finished = stored.finished
        stored.manifest["resolved"] = runfolder.json_value(prepared[-1])
        runfolder.mark_resumed(stored)
        the_run = stored
    else:
        options = {**vars(build_parser().parse_args([])), **settings.to_dict()}
        the_run = runfolder.create(run_dir, COMMAND, settings=settings.to_dict(),
                              options=options, total=settings.episodes,
                              extra={"resolved": prepared[-1]})
        finished = False
    with the_run:
        return train(the_run, settings, prepared, finished=finished,
                     stop_after=stop_after, progress=progress)


def check_stored(stored: runfolder.Run) -> None:
    """What a resume reads, read before anything is computed."""
    from flax import serialization

    if stored.finished:
        stored.require("summary.json", reader=runfolder.read_json)
    elif stored.done > 0:
        stored.require("checkpoint.msgpack",
                       reader=lambda p: serialization.msgpack_restore(p.read_bytes()))


def train(run_: runfolder.Run, settings: GymnaxSettings, prepared, *, finished: bool,
          stop_after: int | None = None, progress: bool = True) -> dict:
    """The computing in an opened run folder: train (from the checkpoint once
    ``run_.done > 0``), evaluate, write the summary and the learning curve."""
    env, env_params, config, hp, s = prepared
    run_dir = run_.path
    if finished:
        results = run_.require("summary.json", reader=runfolder.read_json)
        print(f"{run_dir}: the run is finished ({s['episodes']} episodes); its "
              "figure is redrawn from its summary", flush=True)
        results["plot"] = str(plot_curves(results, run_dir / "learning_curve.png"))
        run_.finish()
        return results

    import jax


    trainer = make_gymnax_trainer(env, env_params, config, s)
    n_ep = s["episodes"]
    base = jax.random.PRNGKey(s["seed"])
    train_key, eval_key = jax.random.fold_in(base, 0), jax.random.fold_in(base, 1)
    state = {
        "carry": trainer.init(seed_keys(train_key, s["seeds"])),
        "episode": 0,
        "history": _history_template(n_ep, s["seeds"]),
    }
    if run_.done > 0:
        template = state
        state = run_.require("checkpoint.msgpack",
                             reader=lambda p: restore_state(p.parent, template))
        if state["episode"] < run_.done:
            raise runfolder.RunError(
                f"--resume {run_dir}: the manifest records {run_.done} episodes done "
                f"but the checkpoint holds {state['episode']}; restore it or start a "
                "new run")
    bar = _progress(n_ep, state["episode"], not progress)
    metadata = {"settings": settings.to_dict()}

    def on_episode(state, result):
        e, history = result.episode - 1, state["history"]
        history["train_return"][e] = result.logs["reward"].sum(axis=1)
        if result.evaluation is not None:
            history["eval_return"][e] = result.evaluation["return"]
        checkpoint.save(run_dir, state, metadata=dict(metadata, episode=e + 1))
        run_.progress(e + 1, files=CHECKPOINT_FILES)
        bar(history, e)

    t0 = time.perf_counter()
    state = train_loop(
        trainer,
        hp,
        state,
        n_episodes=n_ep,
        eval_every=s["eval_every"],
        eval_key=eval_key,
        on_episode=on_episode,
        stop_after=stop_after,
    )
    wall = time.perf_counter() - t0
    # The last evaluation so far (the final one unless stopped early).
    evals = state["history"]["eval_return"][: state["episode"]]
    done = ~np.isnan(evals).any(axis=1)
    final = evals[done][-1] if done.any() else np.full(s["seeds"], np.nan)
    results = _summarise(s, state["history"], final, wall)
    results["episodes_done"] = int(state["episode"])
    results["run_dir"] = str(run_dir)
    if state["episode"] < n_ep:  # stopped early: the run goes on with --resume
        print(f"stopped after episode {state['episode']} of {n_ep}; continue with "
              f"--resume {run_dir}", flush=True)
        return results
    results["plot"] = str(plot_curves(results, run_dir / "learning_curve.png"))
    files.atomic_write(run_dir / "summary.json",
                           json.dumps(runfolder.json_value(results), indent=2))
    run_.finish()
    return results


def _summarise(settings, history, final, wall) -> dict:
    import jax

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
    plt = pyplot()

    s = results["settings"]
    episodes = np.asarray(results["eval_episodes"])
    evals = np.asarray(results["eval_return"], dtype=float)
    train = np.asarray(results["train_return"], dtype=float)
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
    parser = build_parser()
    with cli.errors(parser):
        prep = cli.prepare(
            parser, argv, COMMAND, build=build_settings, free=("stop_after",),
            default_dir=lambda a, s: cli.default_run_dir(
                f"td3-{s.env}-{s.protocol}"))
        settings, args = prep.settings, prep.args
        prepared = prepare_run(settings)
        finished = bool(prep.resumed and prep.run.finished)
        if prep.resumed:
            check_stored(prep.run)
        the_run = prep.start(total=settings.episodes, unit="episodes",
                             extra={"resolved": prepared[-1]})
        with the_run:
            results = train(the_run, settings, prepared, finished=finished,
                            stop_after=args.stop_after, progress=not args.no_progress)
        runfolder.write_output_json(args.json, results)
    per_seed = ", ".join(f"{x:.1f}" for x in results["final_eval_per_seed"])
    print(
        f"{settings.env} {settings.protocol}: final deterministic eval "
        f"mean {results['final_eval_mean']:.1f} ± {results['final_eval_std']:.1f} "
        f"(min {results['final_eval_min']:.1f}); per seed [{per_seed}]; run folder "
        f"{the_run.path}"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
