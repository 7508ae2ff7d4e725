"""What every benchmark shares: the machine it ran on, the best-of-N timing of a
jitted call, the bare periodic Poisson solve that the flow benchmarks divide by, and
the output options of a command that writes no run folder."""

from __future__ import annotations

import argparse
import os
import platform
import time

import numpy as np

from experiments import cli


def machine() -> dict:
    """The CPU count, the platform, jax's version and its default backend."""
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


def add_output_arguments(parser: argparse.ArgumentParser) -> None:
    """``--json`` and ``--no-progress``: a benchmark writes no run folder."""
    cli.add_output_arguments(
        parser,
        kind="a benchmark",
        progress_help="no progress lines (the timing rounds on stderr)",
    )


def add_timing_arguments(parser: argparse.ArgumentParser) -> None:
    """The rollout length and the timed calls of the step benchmarks."""
    parser.add_argument(
        "--steps", type=cli.positive_int, default=160, help="solver steps timed"
    )
    parser.add_argument(
        "--repeats", type=cli.positive_int, default=5, help="timed calls (best kept)"
    )
