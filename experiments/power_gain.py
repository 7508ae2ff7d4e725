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

import argparse
import sys

from experiments import cli, drag_reduction
from jaxflow import paper

COMMAND = "experiments.power_gain"


def build_parser() -> argparse.ArgumentParser:
    from jaxflow.envs.cylinders import FILTERS

    p = cli.make_parser("python -m experiments.power_gain", __doc__)
    drag_reduction.add_common_arguments(p, explore_std=paper.EXPLORE_STD_POWER)
    g = p.add_argument_group("power task")
    g.add_argument(
        "--cd0",
        type=float,
        default=None,
        help="Cd0 in eta (default: measured, control cylinders at rest)",
    )
    g.add_argument(
        "--c-f",
        default=None,
        help="skin-friction coefficient: a number, or 'tank' for 0.0097 "
        "(default: 0.027 / Re_d^(1/7) at the flow's Re)",
    )
    g.add_argument(
        "--filter",
        choices=FILTERS,
        default="none",
        help="Kalman filter on the observation",
    )
    return p


def settings_from_args(args):
    from agents.settings import SettingsError
    from experiments.flow_settings import Settings

    c_f = args.c_f
    if c_f == "tank":
        c_f = paper.skin_friction_coefficient(paper.TANK_RE_SMALL)
    elif c_f is not None:
        try:
            c_f = float(c_f)
        except ValueError:
            raise SettingsError(
                f"--c-f must be a number or 'tank', got {c_f!r}"
            ) from None
    settings = Settings(
        **drag_reduction.common_settings(args),
        reward="power",
        filter=args.filter,
        one_action=True,
        cd0=args.cd0,
        c_f=c_f,
    )
    drag_reduction.check_before_computing(settings, args)
    return settings


def print_summary(results: dict) -> None:
    import numpy as np

    print(
        f"{results['episodes_done']} episodes; Cd0 = {results['cd0']:.4f}; last "
        f"episode's mean over t >= {results['t_late']:g} per seed: eta "
        f"{np.round(results['eta_late_mean'][-1], 4).tolist()}, eps2 "
        f"{np.round(results['eps2_late_mean'][-1], 3).tolist()}"
    )
    if results.get("static_eta_max"):
        m = results["static_eta_max"]
        print(
            f"best static eta along eps1 = -eps2: {m['eta']:.4f} at eps2 = "
            f"{m['eps2']:.3f} (static sweep)"
        )
    drag_reduction.print_files(results)


def main(argv=None) -> int:
    return drag_reduction.main(
        argv,
        build_settings=settings_from_args,
        parser=build_parser(),
        describe=print_summary,
        command=COMMAND,
    )


if __name__ == "__main__":
    sys.exit(main())
