"""TD3 learns to cut the main cylinder's drag on the simulated flow (the main job).

    python -m experiments.drag_reduction                      # the paper's task, 1 seed
    python -m experiments.drag_reduction --seeds 5 --run-dir runs/drag-paper
    python -m experiments.drag_reduction --resume runs/drag-paper
    python -m experiments.drag_reduction --case I --sensor-noise 0.5 --seeds 5
    python -m experiments.drag_reduction --cells-per-d 32 --eval-every 1

Fan et al. (arXiv 2003.03419), Sec. 3.1 and Table 1: from the developed wake at t = 80
D/U, every 0.12 D/U the agent observes the main cylinder's (Cd, Cl) and sets the two
control cylinders' rotation rates eps = a eps_max (eps_max 5); after each episode
(t = 130, 417 actions) 1000 critic updates. Default reward -sgn(Cd) Cd^2 (case III's)
without the Kalman filter, as the published simulation ran. ``--case`` sets the reward
and the filter as the paper's cases do (I: -sgn(Cd) Cd^2 - 0.1 Cl^2 with the filter,
II: the same without, III: -sgn(Cd) Cd^2 with the filter).

The time step is the paper's 0.0075 D/U at 24 cells per D; at other resolutions
(``--cells-per-d 32``) it follows the stability limit, ``0.12 / k`` for the smallest
whole ``k`` under ``min(0.0075 x 24 / n, 0.8 x the limit)``, so that a control
interval stays 0.12 D/U of whole steps (``--dt`` must divide it too). Every
per-episode number is a mean over the late window ``t >= t_start + t_settle``
(``--t-settle``, 5 D/U); an episode that ends before it is refused.

All seeds train as one vmapped program (sharded over the devices when there are
several, and over several processes with ``--coordinator HOST:PORT --num-processes N
--process-id I``, or ``--distributed`` under a scheduler jax knows, SLURM; the first
process writes the run folder); the run folder (one run protocol,
``agents.runfolder``) holds the manifest config.json, metrics.csv, traces/, the
checkpoint of every episode, summary.json and the figures. A killed run continues
bit for bit with ``--resume RUN_DIR`` (options typed beside it must equal the stored
ones; a finished run has its summary and figures rewritten, nothing computed).
``--eval-every K`` evaluates the deterministic policy after every K-th episode and
the last, with its late-window Cd, Cl, eps1, eps2 in metrics.csv (``eval_*``) and
summary.json.
"""

from __future__ import annotations

import sys

from experiments.flowrl import options, report, training

COMMAND = "experiments.drag_reduction"


def build_parser():
    return options.drag_parser(__doc__)


def main(argv=None) -> int:
    """Parse, check everything checkable (exit 2 with one line on bad input), run,
    print the result."""
    return training.main_job(
        build_parser(), argv, COMMAND, options.drag_settings, report.drag_summary
    )


if __name__ == "__main__":
    sys.exit(main())
