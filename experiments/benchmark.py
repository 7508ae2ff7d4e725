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

from agents import runfolder
from experiments import cli
from experiments.bench import breakdown, env, gpu, peers, solver, tank, td3, train

#: Each subcommand: its module (``add_arguments``, ``check``, ``run``), its line in
#: the list of subcommands and its description.
SUBCOMMANDS = {
    "solver": (
        solver,
        "flow solver on the paper grid",
        "Compile time, steps per second (one flow and a vmapped batch of 4) and the "
        "step against a bare rFFT Poisson solve, for each body treatment with two "
        "projections and with the lagged pressure (only --immersion's if given).",
    ),
    "breakdown": (
        breakdown,
        "where the flow step's time goes",
        "The step's pressure solves, advection, bodies and the rest, each measured "
        "inside the compiled step by difference (the step again with that part "
        "replaced by a cheap stand-in), the solve's own pieces and the step's "
        "kernel count, all against a bare rFFT Poisson solve in the same run "
        "(experiments.bench.breakdown).",
    ),
    "env": (
        env,
        "environment step against bare solver steps",
        "One environment step (its 16 solver steps, observation, reward) against "
        "the 16 bare solver steps.",
    ),
    "td3": (
        td3,
        "TD3: 1000 updates at batch 512",
        "The same as python -m experiments.bench_td3.",
    ),
    "train": (
        train,
        "the main job: seeds x episodes, and 1 seed",
        "The main job's wall time: --seeds vmapped seeds x --episodes episodes of "
        "the drag task, and the per-seed cost of those seeds against one seed over "
        "the first --compare-episodes episodes, measured in the same process.",
    ),
    "tank": (
        tank,
        "the tank link's cost per control step",
        "The tank link's io_callback, protocol T round trip and protocol A request "
        "costs (experiments.bench.tank).",
    ),
    "peers": (
        peers,
        "our step beside jax-cfd's and PhiFlow's",
        "Our three-body step and each peer's standard incompressible step (the "
        "peers extra) on the same grid, one subprocess per peer, one after "
        "another; a peer not installed is skipped (experiments.bench.peers).",
    ),
    "gpu": (
        gpu,
        "vmapped flows and the main job on a GPU",
        "ns per cell-step of 1, 8, 64 and 256 vmapped flows and the main job's "
        "episode time for 5 and 64 seeds, on the first device; where only a CPU "
        "exists it says so and runs a reduced version (experiments.bench.gpu).",
    ),
}


def build_parser() -> argparse.ArgumentParser:
    p = cli.make_parser("python -m experiments.benchmark", __doc__)
    sub = p.add_subparsers(dest="what", required=True, metavar="SUBCOMMAND")
    for name, (module, help, description) in SUBCOMMANDS.items():
        module.add_arguments(
            sub.add_parser(
                name,
                help=help,
                description=description,
                formatter_class=cli.HelpFormatter,
            )
        )
    return p


def subcommand(parser: argparse.ArgumentParser, what: str) -> argparse.ArgumentParser:
    """The subcommand's parser (its errors name it: ``... benchmark solver: error``)."""
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            return action.choices[what]
    return parser


def main(argv=None):
    parser = build_parser()
    args = parser.parse_args(argv)
    with cli.errors(subcommand(parser, args.what)):
        runfolder.check_output_file(args.json, "--json")
        module = SUBCOMMANDS[args.what][0]
        module.check(args)  # every refusal before anything is computed
        result = module.run(args)
        runfolder.write_output_json(args.json, result)
    return result


if __name__ == "__main__":
    main()
