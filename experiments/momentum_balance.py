"""The force on the three bodies from a control-volume momentum balance (issue 9).

    python -m experiments.momentum_balance --preset paper --eps 5 --json out.json

Starts from the cached developed wake (t = 80 by default), spins the control cylinders
at (eps1, eps2) = (-E, E) (each outer surface moving downstream, Fan et al. 2020 §3.1),
lets the flow settle for ``--t-settle`` D/U, then over ``--t-average`` D/U measures the
force on everything inside a rectangle around the three bodies (their bounding box grown
by ``--margin`` D) from the momentum balance of ``jaxflow.momentum``, beside the
solver's penalisation forces on each body and their sum. Coefficients use the main
cylinder's D for every body: Cd = 2 F_x, Cl = 2 F_y.
"""

from __future__ import annotations

import argparse
import json
import math
import pathlib
import sys
import time


class _Parser(argparse.ArgumentParser):
    def error(self, message):
        # One line, no usage block; status 2 as argparse's own errors.
        self.exit(2, f"{self.prog}: error: {message}\n")


def build_parser() -> argparse.ArgumentParser:
    p = _Parser(
        prog="python -m experiments.momentum_balance",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--preset", choices=["paper", "published_code"], default="paper")
    p.add_argument(
        "--eps",
        type=float,
        required=True,
        help="rotation rate E: eps1 = -E (upper cylinder), eps2 = +E",
    )
    p.add_argument("--cells-per-d", type=int, default=None)
    p.add_argument(
        "--t-start", type=float, default=80.0, help="developed wake to start from"
    )
    p.add_argument("--t-settle", type=float, default=5.0)
    p.add_argument("--t-average", type=float, default=5.0)
    p.add_argument(
        "--margin",
        type=float,
        default=0.5,
        help="CV = the bodies' bounding box grown by this much on every side (D)",
    )
    p.add_argument("--json", type=pathlib.Path, default=None, help="write results here")
    p.add_argument("--no-progress", action="store_true")
    return p


def _finite(*values) -> bool:
    return all(math.isfinite(v) for v in values)


def format_table(result: dict) -> str:
    """The printed table: per-body coefficients, their sum, the CV force and terms."""
    s = result["balance"]

    def c(f):
        return f"{2 * f[0]:9.4f} {2 * f[1]:9.4f}"

    lines = [
        f"{'':>24} {'Cd':>9} {'Cl':>9} {'Cd (p)':>9} {'Cl (p)':>9}",
    ]
    for name, f in s["per_body"].items():
        lines.append(f"{name:>24} {c(f['total'])} {c(f['pressure'])}")
    lines.append(
        f"{'sum of bodies':>24} {c(s['bodies_total'])} {c(s['bodies_pressure'])}"
    )
    lines.append(f"{'CV total':>24} {c(s['cv_total'])}")
    for label, key in (
        ("storage", "storage"),
        ("momentum flux", "flux"),
        ("pressure", "pressure"),
        ("viscous", "viscous"),
    ):
        lines.append(f"{'  ' + label:>24} {c(s[key])}")
    lines.append(f"{'mismatch (CV - sum)':>24} {c(s['mismatch'])}")
    lines.append(f"{'per-step residual rms':>24} {c(s['residual_rms'])}")
    return "\n".join(lines)


def main(argv=None) -> dict:
    parser = build_parser()
    args = parser.parse_args(argv)
    if not _finite(args.eps, args.t_start, args.t_settle, args.t_average, args.margin):
        parser.error(
            "--eps, --t-start, --t-settle, --t-average and --margin must be finite"
        )
    if args.t_start <= 0 or args.t_settle < 0 or args.t_average <= 0:
        parser.error("--t-start and --t-average must be > 0 and --t-settle >= 0")
    if args.margin <= 0:
        parser.error(f"--margin must be > 0, got {args.margin:g}")

    from jaxflow.config import PRESETS

    changes = {}
    if args.cells_per_d is not None:
        changes["cells_per_d"] = args.cells_per_d
    try:
        config = PRESETS[args.preset](**changes)
        if abs(args.eps) > config.max_rotation:
            # A different config: the cached wake is recomputed for it.
            config = config.replace(max_rotation=abs(args.eps))
    except ValueError as e:
        parser.error(str(e))
    n_average = int(round(args.t_average / config.dt))
    if n_average < 1:
        parser.error(
            f"--t-average {args.t_average:g} is below one time step dt = {config.dt:g}"
        )

    from jaxflow import momentum

    try:
        cv = momentum.around_bodies(config, args.margin)
    except ValueError as e:
        parser.error(str(e))

    import jax
    import numpy as np

    from jaxflow.solver import check_finite
    from jaxflow.wake import developed_wake, run_from_rest

    rotation = np.array([0.0, -args.eps, args.eps])
    grid = config.grid
    x0, x1, y0, y1 = cv.bounds
    print(
        f"{config.name}: {grid.nx} x {grid.ny} cells, Re {config.re:g}, dt "
        f"{config.dt:g}, (eps1, eps2) = ({-args.eps:g}, {args.eps:g}); CV "
        f"[{x0:.4g}, {x1:.4g}] x [{y0:.4g}, {y1:.4g}] D (margin {args.margin:g})",
        file=sys.stderr,
    )
    start = time.perf_counter()
    state = developed_wake(config, args.t_start, progress=not args.no_progress)
    if args.t_settle > 0:
        state = run_from_rest(
            config,
            args.t_start + args.t_settle,
            rotation=rotation,
            progress=not args.no_progress,
            state=state,
        )
    t0 = float(state.t)
    rollout = jax.jit(momentum.make_balance_rollout(config, n_average, cv))
    state, trace = rollout(state, jax.numpy.asarray(rotation, state.u.dtype))
    trace = jax.device_get(trace)
    check_finite(trace.forces, t0, config.dt, int(state.n) - n_average)
    summary = momentum.summarise_balance(trace, cv, config)
    wall = time.perf_counter() - start
    result = {
        "config": config.to_dict(),
        "eps": [-args.eps, args.eps],
        "margin": args.margin,
        "t_start": args.t_start,
        "t_average_from": t0,
        "t_end": float(state.t),
        "wall_time_s": wall,
        "balance": summary,
    }
    print(
        f"{config.name}, eps2 = -eps1 = {args.eps:g}: mean over t = {t0:.2f} ... "
        f"{float(state.t):.2f} ({summary['steps']} steps); CV [{x0:.4g}, {x1:.4g}] x "
        f"[{y0:.4g}, {y1:.4g}] D around {', '.join(summary['cv']['bodies'])}"
    )
    print(format_table(result))
    print(f"{wall:.1f} s (compile included)")
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(result, indent=2))
    return result


if __name__ == "__main__":
    main()
