"""Whose force is it? The main cylinder's force with a sub-cell gap, by resolution.

    python -m experiments.force_split --gap 0.025 --u-in 0
    python -m experiments.force_split --gap 0.025 --u-in 1

Issue 9: in the ``paper`` preset the gap between the main cylinder and a control
cylinder (0.025 D) is 0.6 cells at 24 cells/D, so their smoothing bands share cells and
the penalisation's reaction there has to be split between them
(``jaxflow.brinkman.penalise``: ``"share"`` books each body its mask share of the cell's
reaction, ``"own"`` the reaction of its own forcing term). The flow is the same either
way, and so is the three bodies' total (which the control-volume balance checks,
``experiments.momentum_balance``); the split is not. This runs the three-cylinder
layout (main cylinder at rest, the control cylinders at ``(-eps, eps)``) in fluid at
rest (``--u-in 0``) or in a stream (``--u-in 1``) from rest, at each resolution of
``--cells``, and prints the main cylinder's and control cylinder 1's mean Cd (over the
second half of ``--t-end``) under both splits, with the total: where the two splits
disagree, no per-body force is defined to better than their difference, and the
resolution at which they meet (the gap a few cells wide) is the one per-body forces
need.
"""

from __future__ import annotations

import argparse
import json
import pathlib
import sys

from experiments.flow_control import add_immersion_argument


def build_parser():
    p = argparse.ArgumentParser(
        prog="python -m experiments.force_split",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--gap", type=float, default=0.025, help="g/D")
    p.add_argument("--u-in", type=float, default=0.0, help="0: fluid at rest")
    p.add_argument("--eps", type=float, default=2.0)
    p.add_argument("--re", type=float, default=100.0)
    p.add_argument("--t-end", type=float, default=2.0)
    p.add_argument("--cells", type=str, default="12,16,24,32,48,64,96,128",
                   help="cells per D, comma-separated")
    p.add_argument("--domain", type=float, nargs=2, default=[8.0, 4.0],
                   metavar=("L", "H"))
    p.add_argument("--json", type=pathlib.Path, default=None)
    add_immersion_argument(p)
    return p


def run(args) -> list[dict]:
    import warnings

    import jax
    import jax.numpy as jnp
    import numpy as np

    from jaxflow.bodies import BandOverlapWarning
    from jaxflow.config import FlowConfig, three_cylinders
    from jaxflow.solver import initial_state, make_rollout

    warnings.simplefilter("ignore", BandOverlapWarning)  # the point of the study
    length, height = args.domain
    rows = []
    for n in [int(c) for c in args.cells.split(",")]:
        bodies = three_cylinders(args.gap, x0=0.3125 * length, height=height)
        base = dict(bodies=bodies, cells_per_d=n, length=length, height=height,
                    re=args.re, max_rotation=abs(args.eps), u_in=args.u_in)
        if args.immersion is not None:
            base["immersion"] = args.immersion
        dt = 0.9 * FlowConfig(dt=1e-6, **base).max_stable_dt
        cfg = FlowConfig(dt=dt, **base)
        steps = int(round(args.t_end / dt))
        row = {"cells_per_d": n, "gap_cells": args.gap * n, "dt": dt, "steps": steps,
               "bands_overlap": bool(args.gap * n < 2 * cfg.mask_width)}
        for split in ("share", "own"):
            rollout = jax.jit(make_rollout(cfg, steps, force_split=split))
            _, f = rollout(initial_state(cfg), jnp.array([0.0, -args.eps, args.eps]))
            cd = 2 * np.asarray(f.total)[steps // 2 :, :, 0].mean(axis=0)
            row[f"main_{split}"] = float(cd[0])
            row[f"control1_{split}"] = float(cd[1])
            row[f"total_{split}"] = float(cd.sum())
        rows.append(row)
        print(f"{n:4d} cells/D, gap {row['gap_cells']:4.2f} cells"
              f"{' (bands overlap)' if row['bands_overlap'] else '                '}: "
              f"main Cd {row['main_share']:+.4f} share, {row['main_own']:+.4f} own "
              f"(differ by {abs(row['main_share'] - row['main_own']):.4f}); control 1 "
              f"{row['control1_share']:+.4f}, {row['control1_own']:+.4f}; total "
              f"{row['total_share']:+.4f}", flush=True)
    return rows


def main(argv=None) -> list[dict]:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        cells = [int(c) for c in args.cells.split(",")]
    except ValueError:
        parser.error(
            f"--cells must be integers separated by commas, got {args.cells!r}")
    if not (cells and min(cells) >= 4 and args.gap > 0 and args.t_end > 0
            and args.re > 0):
        parser.error("need --cells >= 4, --gap > 0, --t-end > 0 and --re > 0")
    try:
        rows = run(args)
    except ValueError as e:
        parser.error(str(e))
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps({"args": {k: str(v) for k, v in
                                                  vars(args).items()},
                                         "rows": rows}, indent=2))
    return rows


if __name__ == "__main__":
    main()
    sys.exit(0)
