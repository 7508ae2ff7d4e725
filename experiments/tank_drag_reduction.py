"""TD3 learns to cut the drag (or to maximise the power gain) in a towing tank.

    python -m jaxflow.tank --port 8100 --speedup 20 &   # or a real tank
    python -m experiments.tank_drag_reduction --tank http://127.0.0.1:8100/ \\
        --episodes 10 --run-dir runs/tank-case-I
    python -m experiments.tank_drag_reduction --tank URL --case II --seeds 5 ...
    python -m experiments.tank_drag_reduction --tank URL --task power ...
    python -m experiments.tank_drag_reduction --resume runs/tank-case-I [--tank URL]

Fan et al. (arXiv 2003.03419), Sec. 4: one 40 s tow per episode (4 s still, then 360
actions at 10 Hz), 1000 critic updates while the carriage returns. ``--case`` picks
the reward and the Kalman filter (I: -sgn(Cd) Cd^2 - 0.1 Cl^2, filtered; II: the same
unfiltered; III: -sgn(Cd) Cd^2, filtered); ``--task power`` learns eta with one action
eps2 = -eps1 and N(0, 0.01^2) exploration, Cd0 measured by a tow at zero rotation
unless ``--cd0`` gives it. The tank speaks protocol T (docs/tank_protocol.md);
a tank with a token needs it: ``--token-file PATH`` (its first line) or
JAXFLOW_TOKEN (``--token TOKEN`` works too, but every user of the machine sees it in
``ps``); the token is never stored, nor printed.

The run folder (``--run-dir``, absent or empty; default runs/tank-case-I-<time> or
runs/tank-power-<time>) gets its manifest, config.json, before the first tow. Seeds
run one after another (one tank), each in RUN_DIR/seed-K; RUN_DIR holds their
metrics together, summary.json and the figures. ``--resume DIR`` is the one way to
continue a run (after a lost link, a kill): from its last checkpoints, against the
same rig; ``--tank``, ``--token``, ``--token-file``, ``--timeout`` and ``--retries``
may be given anew beside it, any other option must equal the stored one. Resuming a
finished run redraws its summary and figures and trains nothing (no tank needed).
Exit status: 2 for a refused input, 1 when the tank fails or the link is lost (the
run can then be resumed).
"""

from __future__ import annotations

import sys

from experiments import cli
from experiments.tank import control, options, report

COMMAND = "experiments.tank_drag_reduction"


def build_parser():
    return options.run_parser(__doc__)


def main(argv=None) -> int:
    return control.tank_command(
        build_parser(),
        argv,
        COMMAND,
        build=options.run_settings,
        default_dir=lambda a, s: cli.default_run_dir(s.name),
        work=control.run_folder,
        summary=report.run_summary,
    )


if __name__ == "__main__":
    sys.exit(main())
