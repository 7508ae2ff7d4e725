"""The paper's tank experiments in one go: cases I, II, III and the power task.

    python -m jaxflow.tank --port 8101 --lockstep --speedup 10 \\
        --reset-s 40 --sensor-noise 1.0 &
    python -m experiments.tank_study --tank http://127.0.0.1:8101/ --seeds 5 \\
        --episodes 12 --run-dir runs/tank-study
    python -m experiments.tank_study --resume runs/tank-study [--tank URL]

Fan et al. (arXiv 2003.03419), Sec. 4 and Figs. 3-4: in the tank, case I (reward
-sgn(Cd) Cd^2 - 0.1 Cl^2 on Kalman-filtered forces) reached the best static drag Cd*
in about 10 episodes, case II (no filter) did worse, case III (no lift term) was
slower; the learned power-gain efficiency eta reached the best static one. The study
folder (``--run-dir``, absent or empty; its manifest records which tasks are done)
holds one run folder of ``experiments.tank_drag_reduction`` per task (case-I,
case-II, case-III, power), trained one after another against the same tank; then one
figure of the three cases' learning curves (cases.png) and a table (printed, and in
study.json): per task the late-window Cd (or eta) of the first and last episodes,
mean +- std over seeds, and per seed the first episode reaching 95 % of the best
static drag reduction. ``--resume DIR`` continues the study: finished tasks are
kept, an interrupted one is resumed from its checkpoints; ``--tank``, ``--token``,
``--token-file``, ``--timeout`` and ``--retries`` may be given anew beside it. A tank
with a token needs it: ``--token-file PATH`` or JAXFLOW_TOKEN (``--token TOKEN``
works too, but every user of the machine sees it in ``ps``); it is never stored.
Exit status: 2 for a refused input, 1 when the tank fails or the link is lost.
"""

from __future__ import annotations

import sys

from experiments import cli
from experiments.tank import control, options, report

COMMAND = "experiments.tank_study"


def build_parser():
    return options.study_parser(__doc__)


def main(argv=None) -> int:
    return control.tank_command(
        build_parser(),
        argv,
        COMMAND,
        build=options.study_settings,
        default_dir=lambda a, s: cli.default_run_dir("tank-study"),
        work=control.run_study,
        summary=lambda results, settings: report.study_table(results),
    )


if __name__ == "__main__":
    sys.exit(main())
