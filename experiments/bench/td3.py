"""1000 TD3 updates at batch 512, their FLOP rate against a matmul chain of the same
shapes, four vmapped seeds, and Stable-Baselines3's TD3 beside them: the library of
``python -m experiments.bench_td3`` and ``benchmark td3``, whose docstring says what
each number measures.
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import sys
import time
from functools import partial

import jax
import jax.numpy as jnp
import numpy as np

from agents import buffer as replay
from agents import runfolder
from agents.settings import SettingsError
from agents.td3 import TD3Config, TD3Params, make_td3, seed_keys, vmap_axes
from agents.trainer import seed_vmapped_update
from experiments import cli
from experiments.bench import common
from jaxflow import paper


def add_arguments(parser: argparse.ArgumentParser) -> argparse.ArgumentParser:
    """Add this benchmark's options to ``parser``."""
    parser.add_argument(
        "--updates", type=cli.positive_int, default=paper.UPDATES_PER_EPISODE,
        help="critic updates timed"
    )
    parser.add_argument(
        "--batch", type=cli.positive_int, default=paper.BATCH_SIZE,
        help="minibatch size"
    )
    cli.add_hidden_argument(parser)
    parser.add_argument(
        "--obs-dim", type=cli.positive_int, default=2, help="observation size"
    )
    parser.add_argument(
        "--action-dim", type=cli.positive_int, default=2, help="action size"
    )
    parser.add_argument(
        "--capacity",
        type=cli.positive_int,
        default=100_000,
        help="transitions in each (full, random) replay buffer",
    )
    parser.add_argument(
        "--seeds", type=cli.positive_int, default=4, help="vmapped batch of seeds"
    )
    parser.add_argument(
        "--repeats", type=cli.positive_int, default=3, help="timed rounds"
    )
    parser.add_argument("--no-sb3", action="store_true", help="skip SB3 even if found")
    parser.add_argument(
        "--sb3-threads",
        type=cli.positive_int,
        nargs="+",
        help="torch thread counts to time SB3 with; the fastest is the baseline "
        "(default: 1 and the CPU count, since torch's OpenMP threads collapse "
        "when the cores are shared)",
    )
    common.add_output_arguments(parser)
    return parser


def buffer_bytes(args: argparse.Namespace) -> int:
    """Memory of the benchmark's replay buffers: one for the single seed, one per
    vmapped seed, and SB3's (float32 obs, next obs, action, reward, two flags)."""
    per = 4 * (2 * args.obs_dim + args.action_dim + 1) + 2
    buffers = 1 + args.seeds + (0 if args.no_sb3 else 1)
    return buffers * args.capacity * per


def check(args: argparse.Namespace) -> None:
    """Refuse, before anything is computed, a batch the buffers cannot fill and
    buffers this machine cannot hold (one :class:`SettingsError` or ``RunError``
    line)."""
    if args.batch > args.capacity:
        raise SettingsError(
            f"--batch {args.batch} is more than the {args.capacity} transitions a "
            "buffer holds (--capacity): no minibatch can be drawn"
        )
    sb3 = "" if args.no_sb3 else ", SB3's"
    n = 1 + args.seeds + (0 if args.no_sb3 else 1)
    runfolder.check_memory(
        buffer_bytes(args),
        f"{n} replay buffers of {args.capacity} transitions (one seed, "
        f"{args.seeds} vmapped{sb3})",
    )


def _dense_flops(m: int, shapes: list[tuple[int, int]]) -> tuple[int, int]:
    """Forward FLOPs of an MLP on ``m`` rows, and those of its first layer."""
    fwd = sum(2 * m * k * n for k, n in shapes)
    return fwd, 2 * m * shapes[0][0] * shapes[0][1]


def update_flops(config: TD3Config) -> dict:
    """Matmul FLOPs of one TD3 update (one critic step + 1/delay actor steps).

    Counted per dense layer ``(m x k) @ (k x n)`` as ``2 m k n`` forward; a
    backward pass costs ``2 m k n`` for the weight gradient plus ``2 m k n`` for the
    input gradient, which the first layer skips when its input is data. Bias adds,
    activations and Adam are O(parameters) and left out (a few per cent).
    """
    b, h = config.batch_size, list(config.hidden)
    o, a = config.obs_dim, config.action_dim
    actor = list(zip([o, *h], [*h, a], strict=True))
    critic = list(zip([o + a, *h], [*h, 1], strict=True))
    fa, fa1 = _dense_flops(b, actor)
    fc, fc1 = _dense_flops(b, critic)
    critic_step = (
        fa  # target actor on s'
        + 2 * fc  # twin target critics on (s', a~)
        + 2 * fc  # twin critics on (s, a)
        + 2 * (2 * fc - fc1)  # their backward pass (weights and inputs)
    )
    actor_step = (
        fa  # pi(s)
        + fc  # Q_1(s, pi(s))
        + fc  # backward through Q_1 to its input (no critic weight gradient)
        + (2 * fa - fa1)  # backward through the actor
    )
    per_update = critic_step + actor_step / config.policy_delay
    return {
        "critic_step": critic_step,
        "actor_step": actor_step,
        "per_update": per_update,
    }


#: ``--no-progress`` silences the timing rounds' lines (set by :func:`run`).
_QUIET = False


def _log(msg: str) -> None:
    if not _QUIET:
        print(
            f"[bench_td3 {time.strftime('%H:%M:%S')}] {msg}",
            file=sys.stderr,
            flush=True,
        )


def _time_rounds(fns: dict, repeats: int) -> dict:
    """Compile/warm each callable once, then time them in interleaved rounds so
    that every variant sees the same background load; min and median per name."""
    out = {}
    for name, fn in fns.items():
        t0 = time.perf_counter()
        jax.block_until_ready(fn())
        out[name] = {"first_call_s": time.perf_counter() - t0, "all_s": []}
        _log(f"{name}: first call {out[name]['first_call_s']:.1f} s")
    for r in range(repeats):
        for name, fn in fns.items():
            t0 = time.perf_counter()
            jax.block_until_ready(fn())
            out[name]["all_s"].append(time.perf_counter() - t0)
        _log(
            f"round {r + 1}/{repeats}: "
            + ", ".join(f"{k} {v['all_s'][-1]:.2f} s" for k, v in out.items())
        )
    for v in out.values():
        v["min_s"] = min(v["all_s"])
        v["median_s"] = statistics.median(v["all_s"])
    return out


def _random_buffer(key, config: TD3Config) -> replay.ReplayBuffer:
    n = config.capacity
    k = jax.random.split(key, 4)
    batch = replay.Transition(
        obs=jax.random.normal(k[0], (n, config.obs_dim)),
        action=jax.random.uniform(k[1], (n, config.action_dim), minval=-1, maxval=1),
        reward=jax.random.normal(k[2], (n,)),
        next_obs=jax.random.normal(k[3], (n, config.obs_dim)),
        terminated=jnp.zeros((n,), bool),
        truncated=jnp.zeros((n,), bool),
    )
    return replay.add(replay.init(n, config.obs_dim, config.action_dim), batch)


def matmul_chain(config: TD3Config, n_iter: int):
    """A ``lax.scan`` of plain matmuls through the critic's layer shapes
    ``(B, obs+act) -> hidden... -> 1``, with a carried dependency so that nothing
    is hoisted out of the loop. Returns (fn, args, FLOPs)."""
    b = config.batch_size
    widths = [config.obs_dim + config.action_dim, *config.hidden, 1]
    keys = jax.random.split(jax.random.PRNGKey(0), len(widths))
    ws = [
        jax.random.normal(k, (m, n)) / np.sqrt(m)
        for k, m, n in zip(keys[:-1], widths[:-1], widths[1:], strict=True)
    ]
    x0 = jax.random.normal(keys[-1], (b, widths[0]))

    @jax.jit
    def chain(x, ws):
        def body(x, _):
            h = x
            for w in ws:
                h = h @ w
            return x + 1e-3 * h, None  # (B, 1) broadcasts onto (B, in)

        return jax.lax.scan(body, x, None, length=n_iter)[0]

    pairs = zip(widths[:-1], widths[1:], strict=True)
    flops = n_iter * sum(2 * b * m * n for m, n in pairs)
    return chain, (x0, ws), flops


def make_sb3(config: TD3Config, n_updates: int):
    """SB3 TD3 ``train(gradient_steps, batch_size)`` with the same networks, on a
    full buffer of random transitions; returns ``(train, info)``, or ``(None,
    reason)`` if stable_baselines3 does not import."""
    # torch's OpenMP threads spin at barriers; on cores shared with other work
    # that collapses SB3 (50 steps: 37 s with 2 threads vs 0.9 s passive, measured
    # here), so let them sleep. Only effective before torch is first imported.
    if "torch" not in sys.modules:
        os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
    try:
        import gymnasium as gym
        import torch
        from stable_baselines3 import TD3 as SB3TD3
        from stable_baselines3.common.logger import configure
    except ImportError as err:
        return None, {"skipped": f"stable_baselines3 not importable ({err.name})"}

    class _Dummy(gym.Env):
        observation_space = gym.spaces.Box(-np.inf, np.inf, (config.obs_dim,))
        action_space = gym.spaces.Box(-1.0, 1.0, (config.action_dim,))

        def reset(self, *, seed=None, options=None):
            return np.zeros(config.obs_dim, np.float32), {}

        def step(self, action):
            return np.zeros(config.obs_dim, np.float32), 0.0, False, False, {}

    model = SB3TD3(
        "MlpPolicy",
        _Dummy(),
        learning_rate=paper.LEARNING_RATE,
        buffer_size=config.capacity,
        learning_starts=0,
        batch_size=config.batch_size,
        tau=paper.TAU,
        gamma=paper.GAMMA,
        policy_delay=config.policy_delay,
        target_policy_noise=paper.TARGET_NOISE,
        target_noise_clip=paper.NOISE_CLIP,
        policy_kwargs={"net_arch": list(config.hidden)},
        device="cpu",
        seed=0,
    )
    model.set_logger(configure(None, [""]))
    rng = np.random.default_rng(0)
    rb = model.replay_buffer
    rb.observations[:] = rng.normal(size=rb.observations.shape)
    rb.next_observations[:] = rng.normal(size=rb.next_observations.shape)
    rb.actions[:] = rng.uniform(-1, 1, size=rb.actions.shape)
    rb.rewards[:] = rng.normal(size=rb.rewards.shape)
    rb.dones[:] = 0.0
    rb.full, rb.pos = True, 0
    model.train(gradient_steps=10, batch_size=config.batch_size)  # warm caches

    def train(threads: int):
        torch.set_num_threads(threads)
        model.train(gradient_steps=n_updates, batch_size=config.batch_size)

    info = {
        "torch": torch.__version__,
        "torch_default_threads": torch.get_num_threads(),
    }
    return train, info


def run(args: argparse.Namespace) -> dict:
    """Run the benchmark, print a summary and return the numbers (``--json`` is
    written by the entry points)."""
    global _QUIET
    _QUIET = bool(getattr(args, "no_progress", False))
    config = TD3Config(
        obs_dim=args.obs_dim,
        action_dim=args.action_dim,
        hidden=tuple(args.hidden),
        batch_size=args.batch,
        capacity=args.capacity,
    )
    td3, hp, n = make_td3(config), TD3Params(), args.updates
    flops = update_flops(config)

    # One seed.
    state = td3.init(jax.random.PRNGKey(0))
    buf = _random_buffer(jax.random.PRNGKey(1), config)
    update = jax.jit(lambda s, b, k: td3.update(s, b, k, n, hp)[0])
    key = jax.random.PRNGKey(2)

    # The matmul reference, in the same process.
    chain, chain_args, chain_flops = matmul_chain(config, n)

    # A vmapped batch of seeds, each with its own buffer; shared counters.
    keys = seed_keys(jax.random.PRNGKey(3), args.seeds)
    states = jax.vmap(td3.init, out_axes=vmap_axes())(keys)
    bufs = jax.jit(
        jax.vmap(lambda k: _random_buffer(k, config), out_axes=replay.vmap_axes())
    )(keys)
    # The trainer's own seed-vmapped update (agents.trainer).
    seeds_update = seed_vmapped_update(td3, n)
    vupdate = jax.jit(lambda s, b, k: seeds_update(s, b, k, hp)[0])
    fns = {
        "single": lambda: update(state, buf, key),
        "matmul_chain": lambda: chain(*chain_args),
        "vmapped": lambda: vupdate(states, bufs, keys),
    }
    sb3, threads = None, sorted(set(args.sb3_threads or [1, os.cpu_count() or 1]))
    if not args.no_sb3:
        sb3_train, sb3 = make_sb3(config, n)
        if sb3_train is not None:
            for t in threads:
                fns[f"sb3_{t}_threads"] = partial(sb3_train, t)
    timed = _time_rounds(fns, args.repeats)
    single, mm, vm = timed["single"], timed["matmul_chain"], timed["vmapped"]
    sb3_runs = {
        t: timed[f"sb3_{t}_threads"] for t in threads if f"sb3_{t}_threads" in timed
    }
    if sb3_runs:
        best = min(sb3_runs, key=lambda t: sb3_runs[t]["min_s"])
        sb3 = (
            sb3_runs[best]
            | sb3
            | {
                "torch_threads": best,
                "by_threads": {str(t): v for t, v in sb3_runs.items()},
            }
        )

    t1, tv, tm = single["min_s"], vm["min_s"], mm["min_s"]
    gflops = flops["per_update"] * n / t1 / 1e9
    mm_gflops = chain_flops / tm / 1e9
    results = {
        "machine": {
            "platform": platform.platform(),
            "processor": platform.processor() or platform.machine(),
            "cpus": os.cpu_count(),
            "jax": jax.__version__,
            "backend": jax.default_backend(),
            "device": str(jax.devices()[0]),
        },
        "settings": {
            "updates": n,
            "batch": config.batch_size,
            "hidden": list(config.hidden),
            "obs_dim": config.obs_dim,
            "action_dim": config.action_dim,
            "seeds_vmapped": args.seeds,
            "repeats": args.repeats,
        },
        "flops_per_update": flops["per_update"],
        "single": single | {"updates_per_s": n / t1, "gflops": gflops},
        "matmul_chain": mm | {"gflops": mm_gflops},
        "fraction_of_matmul_rate": gflops / mm_gflops,
        "vmapped": vm
        | {
            "per_seed_s": tv / args.seeds,
            "aggregate_updates_per_s": args.seeds * n / tv,
            "aggregate_vs_single": (args.seeds * n / tv) / (n / t1),
        },
        "sb3": sb3,
    }
    if sb3 is not None and "min_s" in sb3:
        results["speedup_vs_sb3"] = sb3["min_s"] / t1
    results["targets"] = {
        "speedup_vs_sb3>=2": results.get("speedup_vs_sb3", float("nan")) >= 2.0,
        "fraction_of_matmul_rate>=0.5": results["fraction_of_matmul_rate"] >= 0.5,
        "vmapped_aggregate>=0.9x_single": results["vmapped"]["aggregate_vs_single"]
        >= 0.9,
    }
    _print(results)
    return results


def _print(r: dict) -> None:
    s, v, m = r["single"], r["vmapped"], r["matmul_chain"]
    n = r["settings"]["updates"]
    print(f"TD3 {n} updates, batch {r['settings']['batch']}, {r['settings']['hidden']}")
    print(
        f"  one seed     {s['min_s']:.2f} s (median {s['median_s']:.2f}, "
        f"compile+first {s['first_call_s']:.1f}) = {s['updates_per_s']:.0f} "
        f"updates/s, {s['gflops']:.0f} GFLOP/s "
        f"({r['flops_per_update'] / 1e9:.3f} GFLOP per update)"
    )
    print(
        f"  matmul chain {m['gflops']:.0f} GFLOP/s -> TD3 reaches "
        f"{100 * r['fraction_of_matmul_rate']:.0f} % of it"
    )
    print(
        f"  vmap {r['settings']['seeds_vmapped']} seeds {v['min_s']:.2f} s = "
        f"{v['per_seed_s']:.2f} s per seed; aggregate "
        f"{v['aggregate_vs_single']:.2f} x one seed"
    )
    sb3 = r["sb3"]
    if sb3 is None:
        print("  SB3          not run (--no-sb3)")
    elif "skipped" in sb3:
        print(f"  SB3          skipped: {sb3['skipped']}")
    else:
        print(
            f"  SB3          {sb3['min_s']:.2f} s (median {sb3['median_s']:.2f}; "
            f"torch {sb3['torch']}, {sb3['torch_threads']} threads) -> JAX is "
            f"{r['speedup_vs_sb3']:.2f} x faster"
        )
    print(
        "  targets:",
        ", ".join(
            f"{k} {'met' if ok else 'NOT met'}" for k, ok in r["targets"].items()
        ),
    )
