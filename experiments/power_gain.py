"""TD3 maximises the power-gain efficiency eta on the simulated flow.

    python -m experiments.power_gain --seeds 5 --run-dir runs/power-paper
    python -m experiments.power_gain --resume runs/power-paper

Fan et al. (arXiv 2003.03419), Sec. 3.2: one action a sets eps2 = a eps_max = -eps1,
and the reward is

    eta = (Cd0 - Cd) - C_f (pi d / D) (|eps1|^3 + |eps2|^3),

the drag saved minus the control cylinders' spin power. Cd0 is the measured mean drag
of the same flow with the control cylinders at rest (10 D/U from the developed wake,
``--cd0`` overrides it); C_f = 0.027 / Re_d^(1/7) at the flow's Re_d = Re_D d/D (0.0150
at Re_D 500; ``--c-f tank`` takes the tank's 0.0097 at Re_d 1270). Exploration
N(0, 0.01^2) as in the paper's power task. The run folder is the drag task's, with
``power_gain.png``: eta per episode over the static eta curve along eps1 = -eps2 (from
the static sweep of the same flow when one exists). The flow, task, learning and run
folder options are the main job's (``experiments.drag_reduction --help``); its
``--resume`` takes only a power_gain run folder.
"""

from __future__ import annotations

import sys

from experiments.flowrl import options, report, training

COMMAND = "experiments.power_gain"


def build_parser():
    return options.power_parser(__doc__)


def main(argv=None) -> int:
    """Parse, check everything checkable (exit 2 with one line on bad input), run,
    print the result."""
    return training.main_job(
        build_parser(), argv, COMMAND, options.power_settings, report.power_summary
    )


if __name__ == "__main__":
    sys.exit(main())
