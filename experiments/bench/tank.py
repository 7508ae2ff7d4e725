"""What the tank link costs per control step: at 10 Hz the tank gives the agent 100
ms per step; this measures what the link spends of it, on this machine, with
everything on loopback:

* the ordered ``io_callback`` itself (a jitted scan of no-op callbacks, less the same
  scan without them), per call;
* a protocol T ``tank.step`` round trip to a lockstep emulator (no pacing), per call;
* a whole live tow of the trainer's compiled acting program (actor + exploration +
  callback + round trip) against that emulator, per step;
* protocol A: an ``agents.serve`` request, in process and over HTTP, for the string
  and the voltage payload (6 x 100 volts).
"""

from __future__ import annotations

import argparse
import math
import statistics
import sys
import tempfile
import threading
import time
import xmlrpc.client

import numpy as np

from agents import serve
from agents.tank.config import ServeConfig
from agents.td3 import TD3Config, TD3Params
from agents.trainer import TrainConfig, make_trainer, precompile
from experiments import cli
from jaxflow import paper
from jaxflow.tank import calibration as tcal
from jaxflow.tank import emulator as te
from jaxflow.tank import protocol as tp
from jaxflow.tank import rpc
from jaxflow.tank.env import make_tank_env


def _per_call(fn, n: int) -> list[float]:
    out = []
    for _ in range(n):
        t0 = time.perf_counter()
        fn()
        out.append(time.perf_counter() - t0)
    return out


def _summary(samples: list[float]) -> dict:
    ms = sorted(1e3 * s for s in samples)
    return {
        "median_ms": statistics.median(ms),
        "p99_ms": ms[min(len(ms) - 1, math.ceil(0.99 * len(ms)) - 1)],
        "n": len(ms),
    }


def callback_overhead(n: int) -> dict:
    import jax
    import jax.numpy as jnp
    from jax.experimental import io_callback

    out = jax.ShapeDtypeStruct((2,), jnp.float32)

    def host(x):
        return np.asarray(x, np.float32)

    def with_cb(x):
        def body(c, _):
            y = io_callback(host, out, c, ordered=True)
            return c + y, None

        return jax.lax.scan(body, x, None, length=n)[0]

    def without(x):
        return jax.lax.scan(lambda c, _: (c + c * 1e-7, None), x, None, length=n)[0]

    times = {}
    for name, f in (("with", jax.jit(with_cb)), ("without", jax.jit(without))):
        x = jnp.ones(2, jnp.float32)
        f(x).block_until_ready()
        best = min(
            _per_call(lambda f=f, x=x: f(x).block_until_ready(), 5)
        )
        times[name] = best
    return {"io_callback_us": 1e6 * (times["with"] - times["without"]) / n, "n": n}


def protocol_t(steps: int) -> dict:
    import jax

    serving = te.serve(te.TankEmulator(lockstep=True, watchdog_s=30.0))
    try:
        env = make_tank_env(serving.url)
        client = env.client
        client.call("tank.start_episode")
        rt = _per_call(lambda: client.call("tank.step", 0.1, -0.1), steps)
        client.call("tank.end_episode")
        cfg = TrainConfig(horizon=env.n_actions, n_updates=paper.UPDATES_PER_EPISODE)
        trainer = make_trainer(env, env.default_params, TD3Config(2, 2), cfg)
        carry = trainer.init(jax.random.split(jax.random.PRNGKey(0), 1))
        hp = TD3Params()
        precompile(trainer, carry, hp, evaluation=False)
        carry = trainer.begin(carry)
        t0 = time.perf_counter()
        carry, _, logs = trainer.act(carry, hp, jax.numpy.int32(0), mode="explore")
        jax.block_until_ready(logs)
        tow = (time.perf_counter() - t0) / env.n_actions
    finally:
        serving.close()
    return {
        "tank_step_round_trip": _summary(rt),
        "trainer_act_per_live_step_ms": 1e3 * tow,
        "live_steps": env.n_actions,
    }


def protocol_a(requests: int) -> dict:
    cal = tcal.example_calibration()
    facts = tp.TankFacts()
    volts = tcal.coefficients_to_volts(
        np.tile([1.0, 0.1], (facts.n_daq, 1)), cal, facts
    )
    tare = tcal.coefficients_to_volts(np.zeros((facts.n_daq, 2)), cal, facts)
    out = {}
    with tempfile.TemporaryDirectory() as run_dir:
        agent = serve.AgentServer(
            ServeConfig(run_dir=run_dir), calibration=cal, facts=facts
        )
        server = serve.make_server(agent, port=0)
        threading.Thread(target=server.serve_forever, daemon=True).start()
        proxy = rpc.connect(f"http://127.0.0.1:{server.port}/")
        try:
            for mode, start, payload in (("string", -1, "0.1_1.171"),
                                         ("voltage", tare, volts)):
                for where, target in (("in_process", agent), ("http", proxy)):
                    target.start_episode(start)
                    call = target.request_stochastic_action
                    call(payload)
                    out[f"{mode}_{where}"] = _summary(
                        _per_call(lambda c=call, p=payload: c(p), requests)
                    )
        except xmlrpc.client.Fault as err:
            raise RuntimeError(f"the agent server faulted: {err}") from err
        finally:
            server.shutdown()
            server.server_close()
            agent.close()
    return out


def add_arguments(parser: argparse.ArgumentParser) -> argparse.ArgumentParser:
    """``--steps``, ``--json PATH``, ``--no-progress``."""
    parser.add_argument(
        "--steps", type=cli.positive_int, default=500,
        help="calls (and requests) timed per measurement",
    )  # fmt: skip
    cli.add_output_arguments(
        parser, kind="a benchmark", progress_help='no "measuring ..." lines on stderr'
    )
    return parser


def check(args: argparse.Namespace) -> None:
    """Nothing to refuse beyond the parser's: every measure runs on loopback."""


def run(args: argparse.Namespace) -> dict:
    """Each measure in turn (``--steps`` calls), printed; return the numbers."""
    progress = not getattr(args, "no_progress", False)
    result = {}
    for name, what, fn in (
        ("io_callback", "the ordered io_callback", callback_overhead),
        ("protocol_t", "protocol T against a lockstep emulator", protocol_t),
        ("protocol_a", "protocol A requests to agents.serve", protocol_a),
    ):
        if progress:
            print(f"measuring {what} ({args.steps} calls) ...", file=sys.stderr,
                  flush=True)
        result[name] = fn(args.steps)
    cb = result["io_callback"]["io_callback_us"]
    t = result["protocol_t"]
    print(f"ordered io_callback: {cb:.1f} us per call ({args.steps} calls)")
    print(
        f"protocol T tank.step round trip (lockstep emulator): "
        f"{t['tank_step_round_trip']['median_ms']:.2f} ms median, "
        f"{t['tank_step_round_trip']['p99_ms']:.2f} ms p99"
    )
    print(
        f"trainer act over a whole live tow ({t['live_steps']} steps): "
        f"{t['trainer_act_per_live_step_ms']:.2f} ms per step"
    )
    for name, s in result["protocol_a"].items():
        print(
            f"protocol A request, {name.replace('_', ' ')}: {s['median_ms']:.2f} ms "
            f"median, {s['p99_ms']:.2f} ms p99"
        )
    return result
