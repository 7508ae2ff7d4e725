"""The Kalman-filter ablation in simulation: cases I, II and III under sensor noise.

    python -m experiments.kalman_ablation --sensor-noise 2.0 --seeds 5 \\
        --run-dir runs/ablation
    python -m experiments.kalman_ablation --resume runs/ablation

Fan et al. (arXiv 2003.03419), Sec. 3.1: in the tank, case I (reward -sgn(Cd) Cd^2 -
0.1 Cl^2, Kalman-filtered forces) reached the best static drag fastest, case II (the
same reward, no filter) did worse, case III (-sgn(Cd) Cd^2, filtered) was slower. Here
the three cases run on the simulated flow with Gaussian noise of std ``--sensor-noise``
added to the observed (Cd, Cl), one after the other.

The run folder (one run protocol, ``agents.runfolder``) belongs to this command and
holds one sub-run folder per case, ``case-I``, ``case-II``, ``case-III``: each a full
run of the main job's library (a run folder of ``experiments.drag_reduction
--case C``, its own manifest, checkpoint and figures). ``--resume DIR`` continues the
case that was running and then the others; a finished ablation has its table and
figure rewritten. The static reference (Cd0, Cd*) is the sweep of the same flow
(``--reference``, else ``runs/sweep-<preset>``), or else its two points measured once
for all three cases (``reference_points.json`` in the ablation folder). Then one
figure of the three learning curves (mean +-1 std over seeds of the true Cd and Cl in
the late window), ``ablation.json`` and a table. The options not listed here are the
main job's (``--t-end``, ``--projections``, ...).
"""

from __future__ import annotations

import sys

from agents import runfolder
from experiments import cli
from experiments.flowrl import options, report, training

COMMAND = "experiments.kalman_ablation"


def build_parser():
    return options.ablation_parser(__doc__)


def main(argv=None) -> int:
    parser = build_parser()
    with cli.errors(parser):
        prep = cli.prepare(
            parser,
            argv,
            COMMAND,
            build=options.ablation_settings,
            default_dir=lambda a, s: cli.default_run_dir("ablation"),
            free=options.FREE,
        )
        result = training.run_ablation(prep)
    if result is not None and runfolder.writes_here():
        report.ablation_table(result)
    return 0


if __name__ == "__main__":
    sys.exit(main())
