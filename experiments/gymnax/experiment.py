"""What a run's settings describe: the gymnax environment, TD3's configs, the memory
every seed needs (checked before anything is computed) and the generic trainer with
its auto-reset adapter (gymnax resets by itself and reports the true successor in
``info["final_observation"]``)."""

from __future__ import annotations

import dataclasses
from typing import TYPE_CHECKING

import numpy as np

from agents import runfolder
from agents.td3 import TD3Config, TD3Params
from agents.trainer import TrainConfig, make_trainer

if TYPE_CHECKING:
    from experiments.gymnax.settings import GymnaxSettings


def make_env(name: str, max_steps: int | None = None):
    """The gymnax environment ``name`` and its params, episodes of ``max_steps``
    steps if given."""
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
