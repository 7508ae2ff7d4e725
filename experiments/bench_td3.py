"""Benchmark: 1000 TD3 updates at batch 512.

    python -m experiments.bench_td3 --json runs/bench_td3.json
    python -m experiments.benchmark td3 --json PATH    (the same)

Measures, in one process and so under the same load:

* the wall time of ``update(..., n_updates=1000)`` (Fujimoto et al. 2018,
  Algorithm 1; Fan et al., arXiv 2003.03419, Table 1: 2 x 256 ReLU, batch 512,
  actor and targets every second critic step), after compilation;
* its achieved GFLOP/s from an exact count of the matmul FLOPs of one update
  (``update_flops``), against a plain chain of matmuls with the same layer shapes
  (``matmul_chain``) timed in the same run;
* the per-seed cost of a ``vmap`` over 4 seeds (each with its own buffer);
* Stable-Baselines3's TD3 ``train(gradient_steps=1000, batch_size=512)`` with the
  same networks, if ``stable_baselines3`` imports (the ``bench`` extra).

Timings are the minimum over ``--repeats`` runs (the least disturbed by other
processes on a shared machine); the median is reported too.
"""

from __future__ import annotations

import sys

from agents import runfolder
from experiments import cli
from experiments.bench import td3


def build_parser():
    return td3.add_arguments(
        cli.make_parser("python -m experiments.bench_td3", __doc__)
    )


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    with cli.errors(parser):
        args = parser.parse_args(argv)
        runfolder.check_output_file(args.json, "--json")
        td3.check(args)
        results = td3.run(args)
        runfolder.write_output_json(args.json, results)
    return 0


if __name__ == "__main__":
    sys.exit(main())
