"""``python -m experiments.bench_tank``: what the tank link costs per control step.

At 10 Hz the tank gives the agent 100 ms per step; this measures what the link spends
of it, on this machine, with everything on loopback:

* the ordered ``io_callback`` itself (a jitted scan of no-op callbacks, less the same
  scan without them), per call;
* a protocol T ``tank.step`` round trip to a lockstep emulator (no pacing), per call;
* a whole live tow of the trainer's compiled acting program (actor + exploration +
  callback + round trip) against that emulator, per step;
* protocol A: an ``agents.serve`` request, in process and over HTTP, for the string
  and the voltage payload (6 x 100 volts).

    python -m experiments.bench_tank [--steps 500] [--json PATH] [--no-progress]
    python -m experiments.benchmark tank ...      (the same, among the benchmarks)

A measurement: it prints a table and writes no run folder (``--json PATH`` also
writes the numbers; ``--no-progress`` drops the "measuring ..." lines on stderr).
"""

from __future__ import annotations

from agents import runfolder
from experiments import cli
from experiments.bench import tank


def build_parser():
    return tank.add_arguments(
        cli.make_parser("python -m experiments.bench_tank", __doc__)
    )


def main(argv=None) -> dict:
    parser = build_parser()
    with cli.errors(parser):
        args = parser.parse_args(argv)
        runfolder.check_output_file(args.json, "--json")
        tank.check(args)
        result = tank.run(args)
        runfolder.write_output_json(args.json, result)
    return result


if __name__ == "__main__":
    main()
