"""The command line of ``python -m experiments.td3_gymnax`` and the settings it
makes: :func:`build_parser`, :func:`build_settings`."""

from __future__ import annotations

import argparse

from experiments import cli
from experiments.gymnax.settings import ENVS, PROTOCOLS, GymnaxSettings
from jaxflow import paper

#: Options that may differ on ``--resume`` (how far the run goes, not what it is).
FREE = ("stop_after",)


def build_parser(doc: str | None = None) -> argparse.ArgumentParser:
    """The command's options (``doc``: its docstring, the help's description)."""
    p = cli.make_parser("python -m experiments.td3_gymnax", doc)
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


def default_dir(args: argparse.Namespace, settings: GymnaxSettings):
    """``runs/td3-<env>-<protocol>-<time>``: the folder of a run without
    ``--run-dir``."""
    return cli.default_run_dir(f"td3-{settings.env}-{settings.protocol}")
