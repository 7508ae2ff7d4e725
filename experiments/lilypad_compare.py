"""Compare the ``published_code`` preset's developed wake with Lily-Pad's snapshot.

    python -m experiments.lilypad_compare --snapshot init.bdim --json runs/lilypad.json
    python -m experiments.lilypad_compare --snapshot init.bdim --t-settle 5 \\
        --t-average 20

Reads the restart snapshot given by ``--snapshot PATH`` (required): the ``init.bdim``
restart file that the authors' published Lily-Pad client ships (the RLFluidControl
code the paper links; t = 100 D/U, g/D = 0.2, Re 500, 24 cells per D on 16 x 8 D,
uncontrolled), a file the user fetches and names here. Reports its pressure drag
as our solver measures it, then continues it with our solver for ``--t-settle`` plus
``--t-average`` D/U and, for comparison, continues our own developed wake (t =
``--t-start``, 80 by default, cached) for the same time. Prints mean Cd (total and
pressure), Cl amplitude and Strouhal number of both over the last ``--t-average`` D/U
(the former ``--t-run T`` is ``--t-average T``, with no settling), and the time-mean
streamwise velocity on the wake centre line 1, 2 and 4 D behind the main cylinder
(sampled every D/U of that window). ``--cells-per-d`` and ``--domain`` say the
snapshot's grid (Lily-Pad's by default); ``--re``, ``--immersion`` and ``--dt`` the
flow that continues it. Prints (and writes ``--json``); writes no run folder.
"""

from __future__ import annotations

import math
import pathlib

import numpy as np

from agents import runfolder
from agents.settings import SettingsError
from experiments import cli
from experiments.momentum_balance import flow_config
from jaxflow import paper

#: The snapshot's geometry: the published code's g/D = 0.2.
PRESETS = ("published_code",)
#: Centre-line samples are taken every this many D/U of the averaging window.
SAMPLE_EVERY = 1.0


def build_parser():
    p = cli.make_parser("python -m experiments.lilypad_compare", __doc__)
    cli.add_flow_arguments(p, presets=PRESETS, preset="published_code")
    for action in p._actions:
        if action.dest in ("cells_per_d", "domain"):
            action.help += "; the snapshot's grid"
        if action.dest == "preset":
            action.help = "flow preset: the snapshot's layout, g/D 0.2"
    g = p.add_argument_group("the snapshot and the windows")
    g.add_argument(
        "--snapshot",
        type=cli.path,
        required=True,
        metavar="PATH",
        help="Lily-Pad restart snapshot (.bdim) to compare with: the init.bdim "
        "restart file shipped with the authors' published Lily-Pad client (required)",
    )
    g.add_argument(
        "--t-start",
        type=float,
        default=paper.T_START,
        help="our developed (uncontrolled, cached) wake to continue, D/U",
    )
    g.add_argument(
        "--t-settle",
        type=float,
        default=0.0,
        help="D/U each start is continued before averaging (default 0)",
    )
    g.add_argument(
        "--t-average",
        type=float,
        default=20.0,
        help="length of the averaging window, D/U (ends each continuation)",
    )
    cli.add_output_arguments(p)
    return p


def check_snapshot(path: pathlib.Path, nx: int, ny: int, cells_per_d: int) -> float:
    """The snapshot's time (D/U) if ``path`` is a ``.bdim`` file of an ``nx x ny``
    grid (one ghost layer); else one :class:`SettingsError` line naming it."""
    path = pathlib.Path(path)
    if not path.is_file():
        raise SettingsError(f"--snapshot: no snapshot file at {path}")
    try:
        with open(path) as f:
            t_cells = float(f.readline())
            float(f.readline())
            rows = sum(1 for line in f if line.strip())
    except (OSError, UnicodeDecodeError, ValueError) as err:
        reason = getattr(err, "strerror", None) or type(err).__name__
        raise SettingsError(
            f"--snapshot {path} is not a Lily-Pad .bdim snapshot ({reason})"
        ) from None
    want = (nx + 2) * (ny + 2)
    if rows != want:
        raise SettingsError(
            f"--snapshot {path} has {rows} cells, not the {want} of a {nx} x {ny} "
            f"grid with ghosts (--cells-per-d {cells_per_d} and --domain must be the "
            "snapshot's)"
        )
    return t_cells / cells_per_d


def check(args):
    """``(config, snapshot_t)`` from the options, every refusal one line, before
    anything is computed."""
    for name in ("t_start", "t_settle", "t_average", "re", "dt"):
        v = getattr(args, name)
        if v is not None and not math.isfinite(v):
            raise SettingsError(f"--{name.replace('_', '-')} must be finite, got {v}")
    for name in ("re", "dt"):
        v = getattr(args, name)
        if v is not None and v <= 0:
            raise SettingsError(f"--{name} must be > 0, got {v:g}")
    if args.t_settle < 0:
        raise SettingsError(f"--t-settle must be >= 0, got {args.t_settle:g}")
    config = flow_config(args.preset, args.cells_per_d, cli.flow_changes(args))
    dt = config.dt
    if round(args.t_start / dt) < 1:
        raise SettingsError(
            f"--t-start {args.t_start:g} is not a time of the wake: it is below one "
            f"time step dt = {dt:g} (the developed wake starts from rest at t = 0)"
        )
    if round(args.t_average / dt) < 1:
        raise SettingsError(
            f"--t-average {args.t_average:g} is below one time step dt = {dt:g}"
        )
    g = config.grid
    snapshot_t = check_snapshot(args.snapshot, g.nx, g.ny, config.cells_per_d)
    return config, snapshot_t


def run_and_measure(config, state, t_settle, t_average, progress):
    """Continue ``state`` for ``t_settle`` D/U, then measure over ``t_average``."""
    import jax.numpy as jnp

    from jaxflow.diagnostics import coefficients, summarise
    from jaxflow.wake import run_from_rest

    totals, pressures, profiles = [], [], []
    main = config.bodies[0]
    xs = [main.x + main.r + k for k in (1.0, 2.0, 4.0)]
    j = int(round(main.y / config.h))

    def record(f):
        totals.append(f.total)
        pressures.append(f.pressure)

    state = state._replace(n=jnp.asarray(int(round(float(state.t) / config.dt))))
    t_from = float(state.t) + t_settle
    t_end = t_from + t_average
    if t_settle > 0:
        state = run_from_rest(config, t_from, state=state, progress=progress)
    chunk_end = float(state.t)
    while chunk_end < t_end - 1e-9:
        chunk_end = min(chunk_end + SAMPLE_EVERY, t_end)
        state = run_from_rest(
            config, chunk_end, state=state, progress=progress, record=record
        )
        u = np.asarray(state.u)
        profiles.append(
            [
                0.5
                * (u[int(round(x / config.h)), j - 1] + u[int(round(x / config.h)), j])
                for x in xs
            ]
        )
    out = {"t_average_from": t_from, "t_end": float(state.t)}
    for label, parts in (("total", totals), ("pressure", pressures)):
        cd, cl = coefficients(np.concatenate(parts))
        out[label] = summarise(cd, cl, config.dt, ["main"])["main"]
    out["centreline_u_mean"] = dict(
        zip(["1D", "2D", "4D"], np.mean(profiles, axis=0).tolist(), strict=True)
    )
    return out


def measure(config, args) -> dict:
    """Both continuations (the expensive part)."""
    from jaxflow.brinkman import make_penalisation, pressure_force
    from jaxflow.lilypad import read_bdim
    from jaxflow.wake import developed_wake

    progress = not args.no_progress
    g = config.grid
    snap = read_bdim(args.snapshot, g.nx, g.ny, config.cells_per_d)
    pen = make_penalisation(
        g,
        config.bodies,
        config.width,
        config.dt,
        None,
        snap.u.dtype,
        config.immersion,
    )
    cd_p, cl_p = 2 * np.asarray(pressure_force(pen, snap.p, config.h))[0]
    result = {
        "config": config.to_dict(),
        "snapshot": str(args.snapshot),
        "t_start": args.t_start,
        "t_settle": args.t_settle,
        "t_average": args.t_average,
        "snapshot_t": float(snap.t),
        "snapshot_pressure_cd": float(cd_p),
        "snapshot_pressure_cl": float(cl_p),
    }
    print(
        f"Lily-Pad snapshot at t = {float(snap.t):.2f}: pressure Cd {cd_p:.4f}, "
        f"Cl {cl_p:.4f} (our mask-gradient integral)"
    )
    windows = (args.t_settle, args.t_average, progress)
    result["from_lilypad"] = run_and_measure(config, snap, *windows)
    ours = developed_wake(config, args.t_start, progress=progress)
    result["from_ours"] = run_and_measure(config, ours, *windows)
    return result


def main(argv=None):
    parser = build_parser()
    with cli.errors(parser):
        args = parser.parse_args(argv)
        runfolder.check_output_file(args.json, "--json")
        config, _ = check(args)
        from jaxflow.wake import check_cache_dir

        check_cache_dir()
        result = measure(config, args)
        for label in ("from_lilypad", "from_ours"):
            r = result[label]
            print(
                f"{label:13s} Cd {r['total']['cd_mean']:.4f} (pressure "
                f"{r['pressure']['cd_mean']:.4f}), Cl amp "
                f"{r['total']['cl_amplitude']:.3f}, St {r['total']['strouhal']:.4f}, "
                "centre-line u "
                + ", ".join(f"{k}: {v:.3f}" for k, v in r["centreline_u_mean"].items())
            )
        runfolder.write_output_json(args.json, result)
    return result


if __name__ == "__main__":
    main()
