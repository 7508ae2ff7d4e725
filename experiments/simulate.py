"""Run one flow at fixed rotation rates and report its force statistics.

    python -m experiments.simulate --preset paper --t-end 100 --average-from 60 \\
        --eps1 -2.5 --eps2 2.5 --json out.json --plot vorticity.png

Fan et al. (2020): rotation rates eps = omega d / (2U), positive counter-clockwise
with y up; control cylinder 1 is the upper one (+y), 2 the lower one.
"""

from __future__ import annotations

import argparse
import json
import math
import pathlib
import sys
import time

import numpy as np

from experiments.flow_control import add_immersion_argument


def parse_domain(text: str) -> tuple[float, float]:
    try:
        length, height = (float(x) for x in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"--domain must look like 16x8 (length x height in D), got {text!r}"
        ) from None
    return length, height


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m experiments.simulate",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument(
        "--preset",
        default="paper",
        choices=["paper", "published_code"],
        help="three-cylinder layout: the paper's g/D = 0.025 or the code's 0.2",
    )
    p.add_argument(
        "--single",
        action="store_true",
        help="main cylinder only (no control cylinders)",
    )
    p.add_argument("--re", type=float, default=None, help="Reynolds number U D / nu")
    p.add_argument("--cells-per-d", type=int, default=None)
    p.add_argument("--domain", type=parse_domain, default=None, help="LxH in D")
    p.add_argument(
        "--x0",
        type=float,
        default=None,
        help="main cylinder centre from the inlet, in D (default 4)",
    )
    p.add_argument("--dt", type=float, default=None, help="time step in D/U")
    p.add_argument("--main-rotation", type=float, default=0.0)
    p.add_argument(
        "--eps1", type=float, default=0.0, help="control cylinder 1 (upper, +y)"
    )
    p.add_argument(
        "--eps2", type=float, default=0.0, help="control cylinder 2 (lower, -y)"
    )
    p.add_argument("--t-end", type=float, default=100.0)
    p.add_argument("--average-from", type=float, default=60.0)
    p.add_argument("--dtype", choices=["float32", "float64"], default="float32")
    p.add_argument(
        "--projections",
        type=int,
        choices=[1, 2],
        default=2,
        help="pressure solves per step (2: Lily-Pad's Heun)",
    )
    add_immersion_argument(p)
    p.add_argument(
        "--force",
        choices=["total", "pressure"],
        default="total",
        help="which force the printed coefficients use (both go to --json)",
    )
    p.add_argument("--json", type=pathlib.Path, default=None, help="write results here")
    p.add_argument(
        "--plot",
        type=pathlib.Path,
        default=None,
        help="save a vorticity picture of the final flow",
    )
    p.add_argument("--no-progress", action="store_true")
    return p


def make_config(args):
    from jaxflow.bodies import Circle
    from jaxflow.config import FlowConfig, paper, published_code

    changes = {}
    if args.re is not None:
        changes["re"] = args.re
    if args.cells_per_d is not None:
        changes["cells_per_d"] = args.cells_per_d
    if args.domain is not None:
        changes["length"], changes["height"] = args.domain
    if args.dt is not None:
        changes["dt"] = args.dt
    changes["dtype"] = args.dtype
    changes["projections"] = args.projections
    if args.immersion is not None:
        changes["immersion"] = args.immersion
    rates = [args.main_rotation] + ([] if args.single else [args.eps1, args.eps2])
    changes["max_rotation"] = max(abs(r) for r in rates)
    base = (paper if args.preset == "paper" else published_code)(**changes)
    if args.single or args.x0 is not None:
        x0 = 4.0 if args.x0 is None else args.x0
        if args.single:
            bodies = (Circle(x0, 0.5 * base.height, 1.0, "main"),)
        else:
            dx = x0 - base.bodies[0].x
            bodies = tuple(Circle(b.x + dx, b.y, b.d, b.name) for b in base.bodies)
        base = FlowConfig(
            **{
                **base.__dict__,
                "bodies": bodies,
                "name": "single" if args.single else base.name,
            }
        )
    return base, np.array(rates)


def main(argv=None) -> dict:
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.dtype == "float64":
        import jax

        jax.config.update("jax_enable_x64", True)
    rates = (args.main_rotation, args.eps1, args.eps2)
    if not all(math.isfinite(r) for r in rates):
        parser.error(f"rotation rates must be finite, got {list(rates)}")
    if not math.isfinite(args.t_end) or not 0 <= args.average_from < args.t_end:
        parser.error("--t-end must be finite and --average-from lie in [0, --t-end)")
    try:
        config, rates = make_config(args)
    except ValueError as e:
        parser.exit(2, f"{parser.prog}: error: {e}\n")
    if args.t_end < config.dt:
        parser.error(f"--t-end {args.t_end:g} is below one time step dt = "
                     f"{config.dt:g}")

    from jaxflow.diagnostics import coefficients, summarise
    from jaxflow.wake import run_from_rest

    totals, pressures = [], []

    def record(forces):
        totals.append(forces.total)
        pressures.append(forces.pressure)

    grid = config.grid
    print(
        f"{config.name}: {grid.nx} x {grid.ny} cells, Re {config.re:g}, "
        f"dt {config.dt:g}, rotation {rates.tolist()}, to t = {args.t_end:g}",
        file=sys.stderr,
    )
    start = time.perf_counter()
    state = run_from_rest(
        config, args.t_end, rotation=rates, progress=not args.no_progress, record=record
    )
    wall = time.perf_counter() - start
    n_steps = int(state.n)
    first = int(round(args.average_from / config.dt))
    names = [b.name for b in config.bodies]
    result = {
        "config": config.to_dict(),
        "rotation": rates.tolist(),
        "t_end": args.t_end,
        "average_from": args.average_from,
        "steps": n_steps,
        "wall_time_s": wall,
        "steps_per_s": n_steps / wall,
        "bodies": {},
    }
    for label, parts in (("total", totals), ("pressure", pressures)):
        cd, cl = coefficients(np.concatenate(parts)[first:])
        result["bodies"][label] = summarise(cd, cl, config.dt, names)
    if args.single:
        from jaxflow.diagnostics import recirculation_length

        result["recirculation_length"] = recirculation_length(
            state.u, config.grid, config.bodies[0]
        )
    shown = result["bodies"][args.force]
    print(
        f"{'body':>10} {'Cd mean':>9} {'Cl mean':>9} {'Cl amp':>8} {'St':>7}"
        f"   ({args.force} force, t >= {args.average_from:g})"
    )
    for name in shown:  # the bodies, then "all": their sum (several bodies)
        s = shown[name]
        print(
            f"{name:>10} {s['cd_mean']:9.4f} {s['cl_mean']:9.4f} "
            f"{s['cl_amplitude']:8.4f} {s['strouhal']:7.4f}"
        )
    print(
        f"{n_steps} steps in {wall:.1f} s ({n_steps / wall:.0f} steps/s, "
        "compile included)"
    )
    if "recirculation_length" in result:
        print(f"recirculation length {result['recirculation_length']:.3f} D")
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(result, indent=2))
    if args.plot:
        from experiments.plots import plot_vorticity

        plot_vorticity(state, config, args.plot)
    return result


if __name__ == "__main__":
    main()
