"""Grid study of the paper flow (issue 9): Cd per body, Cl amplitude and St on the
anti-diagonal eps2 = -eps1, by resolution and band width.

    python -m experiments.grid_study --preset paper --out runs/grid-paper

Fan et al. (arXiv 2003.03419, Table 1) run 24 cells per D. For each resolution n (and
each smoothing half-width of ``--mask-widths``, in cells) the time step is scaled with
the cell, dt = 0.0075 * 24 / n (the preset's Courant numbers), the uncontrolled wake is
developed to ``--t-start`` (cached per configuration, ``jaxflow.wake``), and every rate
of ``--eps`` is held for ``--t-settle`` D/U and averaged over ``--t-average`` D/U (the
static sweep's measurement). Per point: each body's mean Cd (total force and pressure
only), the three bodies' sum, the main cylinder's mean Cl, Cl amplitude and Strouhal
number. The table is written to ``OUT/grid_study.json`` after every point; a rerun
skips the points it holds.
"""

from __future__ import annotations

import argparse
import json
import pathlib
import sys
import time

from experiments.flow_control import add_immersion_argument


def build_parser():
    p = argparse.ArgumentParser(prog="python -m experiments.grid_study",
                                description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--preset", choices=["paper", "published_code"], default="paper")
    p.add_argument("--cells", default="24,32,48", help="cells per D, comma-separated")
    p.add_argument("--mask-widths", default="1", help="band half-widths in cells")
    p.add_argument("--eps", default="0,2.5,5", help="eps2 = -eps1 values")
    p.add_argument("--t-start", type=float, default=80.0)
    p.add_argument("--t-settle", type=float, default=5.0)
    p.add_argument("--t-average", type=float, default=10.0)
    add_immersion_argument(p)
    p.add_argument("--out", type=pathlib.Path, required=True)
    return p


def measure(config, wake, eps, n_settle, n_average):
    """Mean per-body coefficients over ``n_average`` steps after ``n_settle`` at
    (eps1, eps2) = (-eps, eps) from ``wake``."""
    import jax
    import jax.numpy as jnp
    import numpy as np

    from jaxflow.diagnostics import summarise
    from jaxflow.solver import Forces, check_finite, make_rollout

    rollout = jax.jit(make_rollout(config, n_settle + n_average))
    _, f = rollout(wake, jnp.array([0.0, -eps, eps], wake.u.dtype))
    f = jax.device_get(f)
    check_finite(Forces(f.total, f.pressure), float(wake.t), config.dt)
    names = [b.name for b in config.bodies]
    out = {}
    for label, forces in (("total", f.total), ("pressure", f.pressure)):
        c = 2 * np.asarray(forces)[n_settle:]
        out[label] = summarise(c[..., 0], c[..., 1], config.dt, names)
    return out


def convergence(rows) -> list[dict]:
    """Per (body treatment, band width, eps) with three or more resolutions: each
    body's Cd by resolution, the observed order of the three finest and Richardson's
    estimate from it (None where they do not converge monotonically, which is then
    the finding: no extrapolation is defensible; ``jaxflow.diagnostics``)."""
    from jaxflow.diagnostics import extrapolate

    groups = {}
    for r in rows:
        key = (r.get("immersion", "brinkman"), r["mask_width"], r["eps"])
        groups.setdefault(key, []).append(r)
    out = []
    for (immersion, w, eps), rs in sorted(groups.items()):
        rs = sorted(rs, key=lambda r: r["cells_per_d"])
        if len(rs) < 3:
            continue
        fine = rs[-3:]
        h = [1.0 / r["cells_per_d"] for r in fine]
        for body in rs[0]["cd"]:
            p, f0 = extrapolate(h, [r["cd"][body] for r in fine])
            out.append({"immersion": immersion, "mask_width": w, "eps": eps,
                        "body": body, "cells": [r["cells_per_d"] for r in rs],
                        "cd": [r["cd"][body] for r in rs], "order": p,
                        "extrapolated": f0})
    return out


def main(argv=None) -> dict:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        cells = [int(c) for c in args.cells.split(",")]
        widths = [float(w) for w in args.mask_widths.split(",")]
        rates = [float(e) for e in args.eps.split(",")]
    except ValueError:
        parser.error("--cells, --mask-widths and --eps are comma-separated numbers")
    if min(cells) < 4 or min(widths) <= 0 or not (args.t_average > 0
                                                   and args.t_settle >= 0):
        parser.error("need cells >= 4, mask widths > 0, --t-average > 0")
    import warnings

    from agents.checkpoint import atomic_write
    from jaxflow.bodies import BandOverlapWarning
    from jaxflow.config import PRESETS
    from jaxflow.wake import developed_wake

    warnings.simplefilter("ignore", BandOverlapWarning)  # measured here, not warned
    args.out.mkdir(parents=True, exist_ok=True)
    path = args.out / "grid_study.json"
    table = json.loads(path.read_text()) if path.exists() else {"rows": []}
    # Rows from before issue 9's body treatment carry no "immersion": they are
    # brinkman's.
    done = {(r["cells_per_d"], r["mask_width"], r["eps"],
             r.get("immersion", "brinkman")) for r in table["rows"]}
    extra = {} if args.immersion is None else {"immersion": args.immersion}
    for n in cells:
        for w in widths:
            dt = 0.0075 * 24 / n
            try:
                cfg = PRESETS[args.preset](cells_per_d=n, dt=dt, mask_width=w,
                                           **extra)
            except ValueError as e:
                parser.error(str(e))
            wake = None
            for eps in rates:
                if (n, w, eps, cfg.immersion) in done:
                    continue
                t0 = time.perf_counter()
                if wake is None:
                    wake = developed_wake(cfg, args.t_start)
                m = measure(cfg, wake, eps, round(args.t_settle / dt),
                            round(args.t_average / dt))
                t, p = m["total"], m["pressure"]
                row = {"cells_per_d": n, "mask_width": w, "eps": eps, "dt": dt,
                       "immersion": cfg.immersion,
                       "cd": {b: t[b]["cd_mean"] for b in t},
                       "cd_pressure": {b: p[b]["cd_mean"] for b in p},
                       "main_cl_mean": t["main"]["cl_mean"],
                       "main_cl_amplitude": t["main"]["cl_amplitude"],
                       "main_strouhal": t["main"]["strouhal"],
                       "wall_s": time.perf_counter() - t0}
                table["rows"].append(row)
                table["preset"] = args.preset
                atomic_write(path, json.dumps(table, indent=2).encode())
                cd, cdp = row["cd"], row["cd_pressure"]
                print(f"{args.preset} {cfg.immersion} {n} cells/D, band {w:g} cell, "
                      f"eps {eps:g}: main "
                      f"Cd {cd['main']:+.4f} (p {cdp['main']:+.4f}), controls "
                      f"{cd['control1']:+.4f} {cd['control2']:+.4f}, sum "
                      f"{cd['all']:+.4f}; "
                      f"main Cl {row['main_cl_mean']:+.3f} amp "
                      f"{row['main_cl_amplitude']:.3f} St {row['main_strouhal']:.3f} "
                      f"({row['wall_s']:.0f} s)", flush=True)
    table["convergence"] = convergence(table["rows"])
    atomic_write(path, json.dumps(table, indent=2).encode())
    for c in table["convergence"]:
        cds = ", ".join(
            f"{n}: {v:+.4f}" for n, v in zip(c["cells"], c["cd"], strict=True))
        ext = c["extrapolated"]
        print(f"{c['immersion']} band {c['mask_width']:g} eps {c['eps']:g} "
              f"{c['body']:>8}: {cds}; order "
              + ("n/a (not monotone)" if ext is None
                 else f"{c['order']:.2f}, Richardson {ext:+.4f}"))
    return table


if __name__ == "__main__":
    main()
    sys.exit(0)
