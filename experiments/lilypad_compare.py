"""Compare the ``published_code`` preset's developed wake with Lily-Pad's snapshot.

    python -m experiments.lilypad_compare --json runs/lilypad.json

Reads the restart snapshot of the paper's published code (``shared/reference``,
t = 100 D/U, g/D = 0.2, Re 500), reports its pressure drag as our solver measures it,
then continues it with our solver for ``--t-run`` D/U and, for comparison, continues our
own developed wake (t = 80, cached) for the same time. Prints mean Cd (total and
pressure), Cl amplitude and Strouhal number of both, and the time-mean streamwise
velocity on the wake centre line 1, 2 and 4 D behind the main cylinder.
"""

from __future__ import annotations

import argparse
import json
import pathlib

import numpy as np

DEFAULT_SNAPSHOT = (
    pathlib.Path(__file__).resolve().parents[1]
    / ".."
    / "shared"
    / ("reference/lilypad_init.bdim")
)


def run_and_measure(config, state, t_run, progress):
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

    t_end = float(state.t) + t_run
    state = state._replace(n=jnp.asarray(int(round(float(state.t) / config.dt))))
    chunk_end = float(state.t)
    while chunk_end < t_end - 1e-9:
        chunk_end = min(chunk_end + 1.0, t_end)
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
    out = {}
    for label, parts in (("total", totals), ("pressure", pressures)):
        cd, cl = coefficients(np.concatenate(parts))
        out[label] = summarise(cd, cl, config.dt, ["main"])["main"]
    out["centreline_u_mean"] = dict(
        zip(["1D", "2D", "4D"], np.mean(profiles, axis=0).tolist(), strict=True)
    )
    return out


def main(argv=None):
    p = argparse.ArgumentParser(
        prog="python -m experiments.lilypad_compare",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--snapshot", type=pathlib.Path, default=DEFAULT_SNAPSHOT)
    p.add_argument("--t-run", type=float, default=20.0)
    p.add_argument("--json", type=pathlib.Path)
    p.add_argument("--no-progress", action="store_true")
    args = p.parse_args(argv)
    if not args.snapshot.exists():
        raise SystemExit(f"error: no snapshot at {args.snapshot} (use --snapshot)")

    from jaxflow.brinkman import make_penalisation, pressure_force
    from jaxflow.config import published_code
    from jaxflow.lilypad import read_bdim
    from jaxflow.wake import developed_wake

    cfg = published_code()
    g = cfg.grid
    snap = read_bdim(args.snapshot, g.nx, g.ny, cfg.cells_per_d)
    pen = make_penalisation(g, cfg.bodies, cfg.width, cfg.dt, None, snap.u.dtype)
    cd_p, cl_p = 2 * np.asarray(pressure_force(pen, snap.p, cfg.h))[0]
    result = {
        "snapshot_t": float(snap.t),
        "snapshot_pressure_cd": float(cd_p),
        "snapshot_pressure_cl": float(cl_p),
    }
    print(
        f"Lily-Pad snapshot at t = {float(snap.t):.2f}: pressure Cd {cd_p:.4f}, "
        f"Cl {cl_p:.4f} (our mask-gradient integral)"
    )
    result["from_lilypad"] = run_and_measure(
        cfg, snap, args.t_run, not args.no_progress
    )
    ours = developed_wake(cfg, 80.0, progress=not args.no_progress)
    result["from_ours"] = run_and_measure(cfg, ours, args.t_run, not args.no_progress)
    for label in ("from_lilypad", "from_ours"):
        r = result[label]
        print(
            f"{label:13s} Cd {r['total']['cd_mean']:.4f} (pressure "
            f"{r['pressure']['cd_mean']:.4f}), Cl amp {r['total']['cl_amplitude']:.3f},"
            f" St {r['total']['strouhal']:.4f}, centre-line u "
            + ", ".join(f"{k}: {v:.3f}" for k, v in r["centreline_u_mean"].items())
        )
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(result, indent=2))
    return result


if __name__ == "__main__":
    main()
