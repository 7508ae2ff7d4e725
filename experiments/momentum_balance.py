"""The force on the three bodies from a control-volume momentum balance (issue 9).

    python -m experiments.momentum_balance --eps1 -5 --eps2 5 --json out.json
    python -m experiments.momentum_balance --preset published_code --t-average 20

Starts from the cached developed wake (``--t-start``, 80 D/U by default), spins the
control cylinders at ``(--eps1, --eps2)`` (the paper's best point is the corner
eps2 = -eps1 = eps_max: each outer surface moving downstream, Fan et al. 2020 §3.1;
the former ``--eps E`` is ``--eps1 -E --eps2 E``), lets the flow settle for
``--t-settle`` D/U, then over ``--t-average`` D/U measures the force on everything
inside a rectangle around the three bodies (their bounding box grown by ``--margin``
D) from the momentum balance of ``jaxflow.momentum``, beside the solver's penalisation
forces on each body and their sum. Coefficients use the main cylinder's D for every
body: Cd = 2 F_x, Cl = 2 F_y. Prints a table (and writes ``--json``); writes no run
folder.
"""

from __future__ import annotations

import math
import sys
import time

from agents import runfolder
from agents.settings import SettingsError
from experiments import cli
from jaxflow import paper


def build_parser():
    from jaxflow.envs.cylinders import PRESETS

    p = cli.make_parser("python -m experiments.momentum_balance", __doc__)
    cli.add_flow_arguments(p, presets=PRESETS)
    g = p.add_argument_group("the point and the windows")
    g.add_argument(
        "--eps1",
        type=float,
        default=0.0,
        help="rotation rate of control cylinder 1 (upper), surface speed / U "
        "(default 0)",
    )
    g.add_argument(
        "--eps2",
        type=float,
        default=0.0,
        help="rotation rate of control cylinder 2 (lower; default 0); the corner "
        "point eps2 = -eps1 = E (the former --eps E) is --eps1 -E --eps2 E",
    )
    g.add_argument(
        "--t-start",
        type=float,
        default=paper.T_START,
        help="the developed (uncontrolled, cached) wake to start from, D/U",
    )
    g.add_argument(
        "--t-settle",
        type=float,
        default=paper.T_SETTLE,
        help="D/U at the rotation after --t-start before averaging",
    )
    g.add_argument(
        "--t-average",
        type=float,
        default=5.0,
        help="length of the averaging window, D/U (ends the run)",
    )
    g.add_argument(
        "--margin",
        type=float,
        default=0.5,
        help="CV = the bodies' bounding box grown by this much on every side (D)",
    )
    cli.add_output_arguments(p)
    return p


def flow_config(preset: str, cells_per_d: int, changes: dict, max_rotation=0.0):
    """The preset's flow with the typed changes; ``max_rotation`` raised to the
    largest rate asked for; without ``--dt``, :func:`experiments.cli.default_dt`. Bad
    values: one :class:`SettingsError` line."""
    from jaxflow.config import PRESETS

    make = PRESETS[preset]
    probe = cli.build_flow(make, {**changes, "cells_per_d": cells_per_d, "dt": 1e-6})
    rotation = max(probe.max_rotation, float(max_rotation))
    return cli.build_flow(
        make, {**changes, "cells_per_d": cells_per_d, "max_rotation": rotation}
    )


def _finite(**values) -> None:
    """Each typed number finite; ``--re`` and ``--dt`` positive too."""
    for name, v in values.items():
        flag = f"--{name.replace('_', '-')}"
        if v is not None and not math.isfinite(v):
            raise SettingsError(f"{flag} must be finite, got {v}")
        if name in ("re", "dt") and v is not None and v <= 0:
            raise SettingsError(f"{flag} must be > 0, got {v:g}")


def check(args):
    """``(config, cv, n_average)`` from the options, every refusal one line, before
    anything is computed."""
    _finite(
        eps1=args.eps1,
        eps2=args.eps2,
        t_start=args.t_start,
        t_settle=args.t_settle,
        t_average=args.t_average,
        margin=args.margin,
        re=args.re,
        dt=args.dt,
    )
    if args.margin <= 0:
        raise SettingsError(f"--margin must be > 0 D, got {args.margin:g}")
    if args.t_settle < 0:
        raise SettingsError(f"--t-settle must be >= 0, got {args.t_settle:g}")
    config = flow_config(
        args.preset,
        args.cells_per_d,
        cli.flow_changes(args),
        max(abs(args.eps1), abs(args.eps2)),
    )
    dt = config.dt
    if round(args.t_start / dt) < 1:
        raise SettingsError(
            f"--t-start {args.t_start:g} is not a time of the wake: it is below one "
            f"time step dt = {dt:g} (the developed wake starts from rest at t = 0)"
        )
    n_average = int(round(args.t_average / dt))
    if n_average < 1:
        raise SettingsError(
            f"--t-average {args.t_average:g} is below one time step dt = {dt:g}"
        )
    from jaxflow import momentum

    try:
        cv = momentum.around_bodies(config, args.margin)
    except ValueError as err:
        raise SettingsError(f"--margin {args.margin:g}: {err}") from None
    return config, cv, n_average


def measure(config, cv, n_average, args) -> dict:
    """The run: developed wake, settling, the averaged balance (the expensive part)."""
    import jax
    import numpy as np

    from jaxflow import momentum
    from jaxflow.solver import check_finite
    from jaxflow.wake import developed_wake, run_from_rest

    rotation = np.array([0.0, args.eps1, args.eps2])
    progress = not args.no_progress
    start = time.perf_counter()
    state = developed_wake(config, args.t_start, progress=progress)
    if args.t_settle > 0:
        state = run_from_rest(
            config,
            args.t_start + args.t_settle,
            rotation=rotation,
            progress=progress,
            state=state,
        )
    t0 = float(state.t)
    rollout = jax.jit(momentum.make_balance_rollout(config, n_average, cv))
    state, trace = rollout(state, jax.numpy.asarray(rotation, state.u.dtype))
    trace = jax.device_get(trace)
    check_finite(trace.forces, t0, config.dt, int(state.n) - n_average)
    summary = momentum.summarise_balance(trace, cv, config)
    return {
        "config": config.to_dict(),
        "eps": [args.eps1, args.eps2],
        "margin": args.margin,
        "t_start": args.t_start,
        "t_settle": args.t_settle,
        "t_average": args.t_average,
        "t_average_from": t0,
        "t_end": float(state.t),
        "wall_time_s": time.perf_counter() - start,
        "balance": summary,
    }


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
    with cli.errors(parser):
        args = parser.parse_args(argv)
        runfolder.check_output_file(args.json, "--json")
        config, cv, n_average = check(args)
        from jaxflow.wake import check_cache_dir

        check_cache_dir()
        grid = config.grid
        x0, x1, y0, y1 = cv.bounds
        print(
            f"{config.name}: {grid.nx} x {grid.ny} cells, Re {config.re:g}, dt "
            f"{config.dt:g}, (eps1, eps2) = ({args.eps1:g}, {args.eps2:g}); CV "
            f"[{x0:.4g}, {x1:.4g}] x [{y0:.4g}, {y1:.4g}] D (margin {args.margin:g})",
            file=sys.stderr,
        )
        result = measure(config, cv, n_average, args)
        summary = result["balance"]
        print(
            f"{config.name}, (eps1, eps2) = ({args.eps1:g}, {args.eps2:g}): mean over "
            f"t = {result['t_average_from']:.2f} ... {result['t_end']:.2f} "
            f"({summary['steps']} steps); CV [{x0:.4g}, {x1:.4g}] x "
            f"[{y0:.4g}, {y1:.4g}] D around {', '.join(summary['cv']['bodies'])}"
        )
        print(format_table(result))
        print(f"{result['wall_time_s']:.1f} s (compile included)")
        runfolder.write_output_json(args.json, result)
    return result


if __name__ == "__main__":
    main()
