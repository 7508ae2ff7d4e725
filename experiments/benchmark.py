"""Benchmarks that measure and print (targets live here and in BENCHMARKS.md).

    python -m experiments.benchmark solver --json solver.json
    python -m experiments.benchmark solver --cells-per-d 32 --immersion bdim
    python -m experiments.benchmark breakdown --json breakdown.json
    python -m experiments.benchmark env --json env.json
    python -m experiments.benchmark td3 --json td3.json
    python -m experiments.benchmark train --json train.json
    python -m experiments.benchmark tank --json tank.json
    python -m experiments.benchmark peers --json peers.json
    python -m experiments.benchmark gpu --json gpu.json

Each subcommand prints its numbers and targets (and writes ``--json``); none writes a
run folder. ``solver``, ``breakdown``, ``env`` and ``train`` build a flow and take the
flow options (``--preset``, ``--cells-per-d``, ``--re``, ``--domain``, ``--immersion``,
``--dt``);
``python -m experiments.benchmark SUBCOMMAND --help`` lists each one's options.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import pathlib
import platform
import time

import numpy as np

from agents import runfolder
from agents.settings import SettingsError
from experiments import cli
from jaxflow import paper


def machine() -> dict:
    import jax

    return {
        "cpu_count": os.cpu_count(),
        "platform": platform.platform(),
        "processor": platform.processor() or platform.machine(),
        "jax": jax.__version__,
        "backend": jax.default_backend(),
    }


def best_time(fn, *args, repeats: int = 5) -> float:
    """Best wall time of ``fn(*args)`` over ``repeats`` calls, after a warm-up call."""
    import jax

    jax.block_until_ready(fn(*args))
    best = float("inf")
    for _ in range(repeats):
        t = time.perf_counter()
        jax.block_until_ready(fn(*args))
        best = min(best, time.perf_counter() - t)
    return best


def bare_poisson(nx: int, ny: int):
    """Periodic rFFT Poisson solve: forward rfft2, divide by the symbol, inverse."""
    import jax.numpy as jnp

    kx = 2 * np.pi * np.fft.fftfreq(nx)
    ky = 2 * np.pi * np.fft.rfftfreq(ny)
    sym = (2 * np.cos(kx)[:, None] - 2) + (2 * np.cos(ky)[None, :] - 2)
    sym[0, 0] = 1.0
    inv = jnp.asarray(1.0 / sym, jnp.float32)

    def solve(b):
        return jnp.fft.irfft2(jnp.fft.rfft2(b) * inv, s=(nx, ny))

    return solve


def time_bare_poisson(nx: int, ny: int, reps: int = 200) -> float:
    """Seconds per bare periodic solve, ``reps`` of them chained in one ``lax.scan``
    (no dispatch overhead, the same way the solver's steps run)."""
    import jax
    import jax.numpy as jnp

    solve = bare_poisson(nx, ny)

    def chain(b):
        def body(x, _):
            return solve(x) + b, None

        return jax.lax.scan(body, b, None, length=reps)[0]

    b = jnp.asarray(np.random.default_rng(0).normal(size=(nx, ny)), jnp.float32)
    return best_time(jax.jit(chain), b, repeats=3) / reps


def bench_env(args) -> dict:
    """Cost of one environment step against the 16 bare solver steps it runs."""
    import jax
    import jax.numpy as jnp

    from jaxflow.envs.cylinders import CylinderEnv, CylinderTask
    from jaxflow.solver import initial_state, make_rollout

    cfg = _flow(args)
    task = CylinderTask(flow=cfg)
    wake = initial_state(cfg, perturbation=0.1)
    env = CylinderEnv(task, wake, np.zeros(2))
    n_actions = args.actions
    spa = task.steps_per_action
    params = env.default_params

    def episode(state, key):
        def body(s, k):
            obs, s, r, *_ = env.step(k, s, jnp.array([-0.5, 0.5]), params)
            return s, r

        return jax.lax.scan(body, state, jax.random.split(key, n_actions))

    _, state = env.reset(jax.random.key(0), params)
    env_time = best_time(
        jax.jit(episode), state, jax.random.key(1), repeats=args.repeats
    )
    roll = jax.jit(make_rollout(cfg, n_actions * spa))
    rot = jnp.array([0.0, -2.5, 2.5], jnp.float32)
    bare_time = best_time(roll, wake, rot, repeats=args.repeats)
    result = {
        "actions": n_actions,
        "steps_per_action": spa,
        "env_step_ms": env_time / n_actions * 1e3,
        "bare_steps_ms": bare_time / n_actions * 1e3,
        "overhead": env_time / bare_time - 1,
        "targets": {"overhead <= 5 %": env_time / bare_time - 1 <= 0.05},
        "machine": machine(),
    }
    print(
        f"environment step (16 solver steps) {result['env_step_ms']:.2f} ms, "
        f"bare 16 steps {result['bare_steps_ms']:.2f} ms: overhead "
        f"{100 * result['overhead']:.1f} % (target <= 5 %)"
    )
    return result


def time_solver(cfg, n: int, repeats: int) -> dict:
    """Compile time, single-flow and vmapped-batch-of-4 step times for ``cfg``."""
    import jax
    import jax.numpy as jnp

    from jaxflow.solver import initial_state, make_rollout

    state = initial_state(cfg, perturbation=0.1)
    rot = jnp.array([0.0, -2.5, 2.5], jnp.float32)
    rollout = jax.jit(make_rollout(cfg, n))
    t = time.perf_counter()
    compiled = rollout.lower(state, rot).compile()
    compile_s = time.perf_counter() - t
    state, _ = compiled(state, rot)  # time a flow that has started, not the impulse
    single = best_time(compiled, state, rot, repeats=repeats) / n
    batch = 4
    states = jax.tree.map(lambda x: jnp.stack([x] * batch), state)
    rots = jnp.stack([rot * (1 + 0.1 * k) for k in range(batch)])
    batched = jax.jit(jax.vmap(make_rollout(cfg, n)))
    per_env = best_time(batched, states, rots, repeats=repeats) / (n * batch)
    return {"compile_s": compile_s, "step_s": single, "batch4_per_env_s": per_env}


def _flow(args):
    """The flow the options ask for (the default dt rule of ``momentum_balance``)."""
    from experiments.validation.flows import flow_config

    return flow_config(args.preset, args.cells_per_d, cli.flow_changes(args))


def bench_solver(args) -> dict:
    cfg = _flow(args)
    grid = cfg.grid
    bare = time_bare_poisson(grid.nx, grid.ny)
    result = {
        "flow": cfg.to_dict(),
        "grid": [grid.nx, grid.ny],
        "dtype": cfg.dtype,
        "steps_timed": args.steps,
        "bare_rfft_poisson_ms": bare * 1e3,
        "schemes": {},
        "machine": machine(),
    }
    print(
        f"solver, {cfg.name} grid {grid.nx} x {grid.ny} ({cfg.cells_per_d} cells/D, "
        f"Re {cfg.re:g}, dt {cfg.dt:g}), {cfg.dtype}; bare rFFT Poisson solve "
        f"{bare * 1e3:.3f} ms"
    )
    # The default body treatment first, then the zeroth-order blend it replaced, each
    # with Lily-Pad's two projections and with the lagged pressure; with --immersion
    # only that treatment's two.
    schemes = [
        (f"heun, {cfg.immersion} (default)", 2, cfg.immersion),
        (f"heun, {cfg.immersion}, lagged pressure", 1, cfg.immersion),
    ]
    if args.immersion is None:
        other = "brinkman" if cfg.immersion == "bdim" else "bdim"
        schemes += [
            (f"heun, {other}", 2, other),
            (f"heun, {other}, lagged pressure", 1, other),
        ]
    else:
        schemes[0] = (f"heun, {cfg.immersion}", 2, cfg.immersion)
    for label, projections, immersion in schemes:
        m = time_solver(
            cfg.replace(projections=projections, immersion=immersion),
            args.steps,
            args.repeats,
        )
        single, per_env = m["step_s"], m["batch4_per_env_s"]
        r = {
            "projections": projections,
            "immersion": immersion,
            "compile_s": m["compile_s"],
            "step_ms": single * 1e3,
            "steps_per_s": 1.0 / single,
            "batch4_per_env_step_ms": per_env * 1e3,
            "batch4_over_single": per_env / single,
            "step_over_bare_solve": single / bare,
        }
        r["targets"] = {
            "steps_per_s >= 400": r["steps_per_s"] >= 400,
            "step_over_bare_solve <= 4": r["step_over_bare_solve"] <= 4,
            "batch4_over_single <= 1.1": r["batch4_over_single"] <= 1.1,
            "compile_s <= 30": r["compile_s"] <= 30,
        }
        result["schemes"][label] = r
        print(f"  {label}: projections per step = {projections}, {immersion}")
        print(f"    compile               {r['compile_s']:8.2f} s")
        print(
            f"    one flow              {r['step_ms']:8.3f} ms/step "
            f"({r['steps_per_s']:5.0f} steps/s)"
        )
        print(
            f"    vmapped batch of 4    {r['batch4_per_env_step_ms']:8.3f} ms per "
            f"env-step ({r['batch4_over_single']:.2f} x single)"
        )
        print(f"    step / bare solve     {r['step_over_bare_solve']:8.2f}")
        for k, ok in r["targets"].items():
            print(f"    target {k:28s} {'met' if ok else 'NOT met'}")
    return result


#: ``train``'s flow options and the ``flow_settings.Settings`` field each one sets.
TRAIN_FLOW_FIELDS = {
    "re": "re",
    "domain": "domain",
    "immersion": "immersion",
    "dt": "dt",
}


def train_settings(args):
    """The main job's settings (``experiments.flowrl.training.Settings``), checked with
    its flow before anything is computed; one :class:`SettingsError` line."""
    from experiments.flowrl.settings import Settings

    if args.compare_episodes < 2:
        raise SettingsError(
            f"--compare-episodes must be >= 2 (episode 1 compiles), got "
            f"{args.compare_episodes}"
        )
    if args.episodes < args.compare_episodes:
        raise SettingsError(
            f"--episodes {args.episodes} must be >= --compare-episodes "
            f"{args.compare_episodes} (the cost ratio compares episodes 2-"
            f"{args.compare_episodes} of both runs)"
        )
    fields = {f.name for f in dataclasses.fields(Settings)}
    changes = dict(
        preset=args.preset,
        projections=args.projections,
        t_end=args.t_end,
        cells_per_d=args.cells_per_d,
        seeds=args.seeds,
        episodes=args.episodes,
    )
    for dest, name in TRAIN_FLOW_FIELDS.items():
        value = getattr(args, dest)
        if value is None:
            continue
        if name not in fields:
            raise SettingsError(
                f"--{dest}: the main job's settings (experiments.flowrl.training) have "
                f"no {name!r} yet"
            )
        changes[name] = value
    try:
        settings = Settings(**changes)
        if hasattr(settings, "flow_config"):
            settings.flow_config()
    except ValueError as err:
        raise SettingsError(str(err).strip().splitlines()[0]) from None
    return settings


def bare_acting_s(settings, repeats: int = 2) -> float:
    """Seconds of one episode of bare acting for ``settings.seeds`` vmapped seeds: the
    environment's steps under a constant action (no policy, no noise, no storing, no
    updates, no records), one jitted program, best of ``repeats`` after a warm-up."""
    import jax
    import jax.numpy as jnp

    from experiments.flowrl.experiment import Experiment

    exp = Experiment(settings, progress=False)
    env, params = exp.env, exp.env_params
    action = jnp.asarray([-1.0, 1.0][: exp.task.action_dim], jnp.float32)

    def episode(key, state):
        def body(s, k):
            _, s, r, *_ = env.step(k, s, action, params)
            return s, r

        keys = jax.random.split(key, exp.task.n_actions)
        return jax.lax.scan(body, state, keys)[1]

    keys = jax.random.split(jax.random.key(0), settings.seeds)
    # Every seed starts from the same developed wake, and a constant action without
    # sensor noise does not read the key: vmapped over the keys alone, the flow would
    # be unbatched and stepped once for all seeds. Each seed gets its own copy, as in
    # training, where the exploration noise makes them differ.
    _, state = env.reset(keys[0], params)
    states = jax.tree_util.tree_map(
        lambda x: jnp.broadcast_to(x, (settings.seeds, *jnp.shape(x))), state
    )
    run = jax.jit(jax.vmap(episode))
    return best_time(run, keys, states, repeats=repeats)


def bench_train(args) -> dict:
    """The main job's wall time: ``--seeds`` vmapped seeds x ``--episodes`` episodes of
    the paper's drag task, and the per-seed cost of those seeds against one seed over
    the first ``--compare-episodes`` episodes, measured in the same process.

    Each episode's wall time is the trainer's (acting in chunks, storing, the 1000
    updates once the buffer holds a batch, the checkpoint and the records); the first
    episode compiles the acting and, on the paper's task (417 transitions an episode,
    batch 512), the second compiles the updates, so the cost ratio uses episodes 3
    and on (episode 2 where only two are compared).
    """
    import tempfile

    from experiments.flowrl.records import read_metrics
    from experiments.flowrl.training import run

    base = train_settings(args)

    def timed(seeds, episodes):
        with tempfile.TemporaryDirectory() as tmp:
            s = base.replace(seeds=seeds, episodes=episodes)
            t0 = time.perf_counter()
            run(s, pathlib.Path(tmp) / "run", progress=not args.no_progress)
            total = time.perf_counter() - t0
            rows = read_metrics(pathlib.Path(tmp) / "run" / "metrics.csv")
        per_episode = [r["wall_s"] for r in rows if r["seed"] == 0]
        return total, per_episode

    print(f"train: {args.preset}, projections {args.projections}, t_end {args.t_end}")
    one_total, one = timed(1, args.compare_episodes)
    print(
        f"  1 seed, {args.compare_episodes} episodes: {one_total:.1f} s "
        f"(episodes {[round(x, 1) for x in one]})"
    )
    many_total, many = timed(args.seeds, args.episodes)
    print(
        f"  {args.seeds} seeds, {args.episodes} episodes: {many_total:.1f} s "
        f"= {many_total / 60:.2f} min (episodes {[round(x, 1) for x in many]})"
    )
    bare = bare_acting_s(base.replace(seeds=args.seeds))
    print(
        f"  bare acting, {args.seeds} seeds, one episode: {bare:.1f} s "
        f"(x {args.episodes} = {bare * args.episodes:.0f} s)"
    )
    over_bare = many_total / (bare * args.episodes)
    k = args.compare_episodes
    # Episode 1 compiles the acting, episode 2 (the paper's task: the first with a
    # full batch) the critic updates: the ratio starts at episode 3 where there is one.
    first = 3 if k >= 3 else 2
    ratio = float(
        (np.mean(many[first - 1 : k]) / args.seeds) / np.mean(one[first - 1 : k])
    )
    # Ten episodes: the measured ones, and the rest at the mean of episodes 2 and on.
    ten = float(sum(many[:10]) + max(0, 10 - len(many)) * np.mean(many[1:]))
    measured = "measured" if len(many) >= 10 else "extrapolated"
    result = {
        "preset": args.preset,
        "projections": args.projections,
        "t_end": args.t_end,
        "seeds": args.seeds,
        "episodes": args.episodes,
        "one_seed_total_s": one_total,
        "one_seed_episode_s": one,
        "many_total_s": many_total,
        "many_episode_s": many,
        "per_seed_cost_ratio": ratio,
        "per_seed_cost_episodes": [first, k],
        "ten_episodes_s": ten,
        "ten_episodes_is": measured,
        "bare_acting_episode_s": bare,
        "over_bare_acting": over_bare,
        "targets": {
            f"{args.seeds} x {args.episodes} episodes <= 1.25 x bare acting": bool(
                over_bare <= 1.25
            ),
            f"{args.seeds} seeds x 10 episodes <= 15 min ({measured})": ten <= 900,
            "per-seed cost ratio <= 1.1": ratio <= 1.1,
        },
        "machine": machine(),
    }
    print(
        f"  {args.seeds} seeds x 10 episodes ({measured}): {ten:.0f} s "
        f"= {ten / 60:.1f} min"
    )
    print(
        f"  {args.seeds} seeds x {args.episodes} episodes / ({args.episodes} x the "
        f"bare acting): {over_bare:.3f} (the updates, chunking, records, checkpoints "
        "and compiles)"
    )
    print(
        f"  per-seed cost of {args.seeds} vmapped seeds / 1 seed (episodes "
        f"{first}-{k}): {ratio:.3f}"
    )
    for name, ok in result["targets"].items():
        print(f"  target {name}: {'met' if ok else 'NOT met'}")
    return result


def _subparser(sub, name: str, help: str, description: str):
    return sub.add_parser(
        name,
        help=help,
        description=description,
        formatter_class=cli.HelpFormatter,
    )


def _add_timing_arguments(s) -> None:
    """The rollout length and the timed calls of the step benchmarks."""
    s.add_argument(
        "--steps", type=cli.positive_int, default=160, help="solver steps timed"
    )
    s.add_argument(
        "--repeats", type=cli.positive_int, default=5, help="timed calls (best kept)"
    )


def build_parser():
    from experiments.bench_td3 import add_output_arguments
    from jaxflow.envs.cylinders import PRESETS

    p = cli.make_parser("python -m experiments.benchmark", __doc__)
    sub = p.add_subparsers(dest="what", required=True, metavar="SUBCOMMAND")
    s = _subparser(
        sub,
        "solver",
        "flow solver on the paper grid",
        "Compile time, steps per second (one flow and a vmapped batch of 4) and the "
        "step against a bare rFFT Poisson solve, for each body treatment with two "
        "projections and with the lagged pressure (only --immersion's if given).",
    )
    cli.add_flow_arguments(s, presets=PRESETS)
    _add_timing_arguments(s)
    add_output_arguments(s)
    b = _subparser(
        sub,
        "breakdown",
        "where the flow step's time goes",
        "The step's pressure solves, advection, bodies and the rest, each measured "
        "inside the compiled step by difference (the step again with that part "
        "replaced by a cheap stand-in), the solve's own pieces and the step's "
        "kernel count, all against a bare rFFT Poisson solve in the same run "
        "(experiments.bench_breakdown).",
    )
    cli.add_flow_arguments(b, presets=PRESETS)
    _add_timing_arguments(b)
    add_output_arguments(b)
    e = _subparser(
        sub,
        "env",
        "environment step against bare solver steps",
        "One environment step (its 16 solver steps, observation, reward) against "
        "the 16 bare solver steps.",
    )
    cli.add_flow_arguments(e, presets=PRESETS)
    e.add_argument(
        "--actions", type=cli.positive_int, default=25, help="environment steps timed"
    )
    e.add_argument(
        "--repeats", type=cli.positive_int, default=3, help="timed calls (best kept)"
    )
    add_output_arguments(e)
    try:
        from experiments import bench_td3
    except ImportError:
        bench_td3 = None
    if bench_td3 is not None:
        t = _subparser(
            sub,
            "td3",
            "TD3: 1000 updates at batch 512",
            "The same as python -m experiments.bench_td3.",
        )
        bench_td3.add_arguments(t)
    tr = _subparser(
        sub,
        "train",
        "the main job: seeds x episodes, and 1 seed",
        "The main job's wall time: --seeds vmapped seeds x --episodes episodes of "
        "the drag task, and the per-seed cost of those seeds against one seed over "
        "the first --compare-episodes episodes, measured in the same process.",
    )
    cli.add_flow_arguments(tr, presets=PRESETS)
    tr.add_argument(
        "--seeds", type=cli.positive_int, default=5, help="vmapped seeds of the job"
    )
    tr.add_argument(
        "--episodes", type=cli.positive_int, default=10, help="episodes of the job"
    )
    tr.add_argument(
        "--compare-episodes",
        type=cli.positive_int,
        default=3,
        help="episodes of the one-seed run the cost ratio compares (>= 2)",
    )
    tr.add_argument(
        "--projections",
        type=int,
        choices=(1, 2),
        default=2,
        help="2: Lily-Pad's Heun; 1: the lagged pressure",
    )
    tr.add_argument(
        "--t-end", type=float, default=paper.T_END,
        help="episode end, D/U (the paper's)"
    )
    add_output_arguments(tr)
    tk = _subparser(
        sub,
        "tank",
        "the tank link's cost per control step",
        "The tank link's io_callback, protocol T round trip and protocol A request "
        "costs (experiments.bench_tank).",
    )
    tk.add_argument(
        "--steps", type=cli.positive_int, default=500, help="calls timed per measure"
    )
    add_output_arguments(tk)
    from experiments import bench_peers

    pe = _subparser(
        sub,
        "peers",
        "our step beside jax-cfd's and PhiFlow's",
        "Our three-body step and each peer's standard incompressible step (the "
        "peers extra) on the same grid, one subprocess per peer, one after "
        "another; a peer not installed is skipped (experiments.bench_peers).",
    )
    bench_peers.add_arguments(pe)
    from experiments import bench_gpu

    gp = _subparser(
        sub,
        "gpu",
        "vmapped flows and the main job on a GPU",
        "ns per cell-step of 1, 8, 64 and 256 vmapped flows and the main job's "
        "episode time for 5 and 64 seeds, on the first device; where only a CPU "
        "exists it says so and runs a reduced version (experiments.bench_gpu).",
    )
    bench_gpu.add_arguments(gp)
    return p


def _chosen(parser, what: str):
    """The subcommand's parser (its errors name it: ``... benchmark solver: error``)."""
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            return action.choices[what]
    return parser


def main(argv=None):
    parser = build_parser()
    args = parser.parse_args(argv)
    with cli.errors(_chosen(parser, args.what)):
        runfolder.check_output_file(args.json, "--json")
        if args.what in ("solver", "breakdown", "env"):
            _flow(args)  # a flow the options cannot build is refused here
        if args.what == "solver":
            result = bench_solver(args)
        elif args.what == "breakdown":
            from experiments import bench_breakdown

            result = bench_breakdown.run(args)
        elif args.what == "env":
            result = bench_env(args)
        elif args.what == "train":
            train_settings(args)
            result = bench_train(args)
        elif args.what == "gpu":
            from experiments import bench_gpu

            result = bench_gpu.run(args)
        elif args.what == "peers":
            from experiments import bench_peers

            result = bench_peers.run(args)
        elif args.what == "tank":
            from experiments import bench_tank

            result = bench_tank.run(args)
        else:
            from experiments import bench_td3

            bench_td3.check(args)
            result = bench_td3.run(args)
        runfolder.write_output_json(args.json, result)
    return result


if __name__ == "__main__":
    main()
