"""Benchmarks that measure and print (targets live here and in BENCHMARKS.md, not in tests).

python -m experiments.benchmark solver --json solver.json
python -m experiments.benchmark td3 --json td3.json
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import platform
import time

import numpy as np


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
    """Best wall time of ``fn(*args)`` over ``repeats`` calls, after one warm-up call."""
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


def bench_solver(args) -> dict:
    import jax
    import jax.numpy as jnp

    from jaxflow.config import paper
    from jaxflow.solver import initial_state, make_rollout

    cfg = paper()
    grid = cfg.grid
    n = args.steps
    state = initial_state(cfg, perturbation=0.1)
    rot = jnp.array([0.0, -2.5, 2.5], jnp.float32)
    rollout = jax.jit(make_rollout(cfg, n))
    t = time.perf_counter()
    compiled = rollout.lower(state, rot).compile()
    compile_s = time.perf_counter() - t
    # Start from a developed-ish flow, not the impulsive start.
    state, _ = compiled(state, rot)
    single = best_time(compiled, state, rot, repeats=args.repeats) / n

    batch = 4
    states = jax.tree.map(lambda x: jnp.stack([x] * batch), state)
    rots = jnp.stack([rot * (1 + 0.1 * k) for k in range(batch)])
    batched = jax.jit(jax.vmap(make_rollout(cfg, n)))
    per_env = best_time(batched, states, rots, repeats=args.repeats) / (n * batch)

    solve = jax.jit(bare_poisson(grid.nx, grid.ny))
    b = jnp.asarray(np.random.default_rng(0).normal(size=grid.shape), jnp.float32)
    reps = 200
    jax.block_until_ready(solve(b))

    def many(b):
        out = b
        for _ in range(reps):
            out = solve(b)
        return out

    bare = best_time(many, b, repeats=3) / reps
    result = {
        "grid": [grid.nx, grid.ny],
        "dtype": cfg.dtype,
        "steps_timed": n,
        "compile_s": compile_s,
        "step_ms": single * 1e3,
        "steps_per_s": 1.0 / single,
        "batch4_per_env_step_ms": per_env * 1e3,
        "batch4_over_single": per_env / single,
        "bare_rfft_poisson_ms": bare * 1e3,
        "step_over_bare_solve": single / bare,
        "targets": {
            "steps_per_s >= 400": 1.0 / single >= 400,
            "step_over_bare_solve <= 4": single / bare <= 4,
            "batch4_over_single <= 1.1": per_env / single <= 1.1,
            "compile_s <= 30": compile_s <= 30,
        },
        "machine": machine(),
    }
    print(f"solver, paper grid {grid.nx} x {grid.ny}, float32")
    print(f"  compile                 {compile_s:8.2f} s")
    print(
        f"  one flow                {single * 1e3:8.3f} ms/step  "
        f"({1 / single:6.0f} steps/s)"
    )
    print(
        f"  vmapped batch of 4      {per_env * 1e3:8.3f} ms per env-step  "
        f"({per_env / single:.2f} x single)"
    )
    print(
        f"  bare rFFT Poisson solve {bare * 1e3:8.3f} ms  "
        f"(step / solve = {single / bare:.2f})"
    )
    for k, ok in result["targets"].items():
        print(f"  target {k:28s} {'met' if ok else 'NOT met'}")
    return result


def main(argv=None):
    p = argparse.ArgumentParser(prog="python -m experiments.benchmark")
    sub = p.add_subparsers(dest="what", required=True)
    s = sub.add_parser("solver", help="flow solver on the paper grid")
    s.add_argument("--steps", type=int, default=160)
    s.add_argument("--repeats", type=int, default=5)
    s.add_argument("--json", type=pathlib.Path)
    try:
        from experiments import bench_td3
    except ImportError:
        bench_td3 = None
    if bench_td3 is not None:
        t = sub.add_parser("td3", help="TD3: 1000 updates at batch 512")
        bench_td3.add_arguments(t)
        if not any(a.dest == "json" for a in t._actions):
            t.add_argument("--json", type=pathlib.Path)
    args = p.parse_args(argv)
    if args.what == "solver":
        result = bench_solver(args)
    else:
        result = bench_td3.run(args)
    if getattr(args, "json", None):
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(result, indent=2))
    return result


if __name__ == "__main__":
    main()
