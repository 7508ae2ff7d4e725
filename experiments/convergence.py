"""Grid convergence of the single fixed cylinder against the literature (issue 9).

    python -m experiments.convergence --re 100 --cells 16,24,32,48 --out runs/conv-re100
    python -m experiments.convergence --re 40 --cells 16,24,32 --out runs/conv-re40

Each resolution is one ``experiments.simulate`` run (``--single``, a 30 D x 20 D domain,
the cylinder 10 D from the inlet, impulsive start with the wake's small cross-flow
bump), written to ``OUT/nN.json`` and skipped when that file exists, so a stopped study
resumes. Time steps: 0.3 h at Re >= 60 (shedding; VALIDATION.md's protocol) unless that
is above the combined stability limit; then, and below Re 60, 0.8 times the limit. The
table gives the mean Cd (total and pressure only), Cl amplitude, Strouhal number and,
for a steady wake, the recirculation length, then the observed order of each three
consecutive grids and Richardson's estimate at h = 0 from it
(``jaxflow.diagnostics.observed_order``: unequal refinement ratios are solved for, not
assumed); ``OUT/convergence.json`` holds it all.

Literature: Re 100 Cd 1.33-1.36, St 0.164-0.166, Cl amplitude about 0.33 (Williamson
1996; Park et al. 1998); Re 40 Cd 1.50-1.60, L/D 2.1-2.3 (Dennis & Chang 1970;
Fornberg 1980).
"""

from __future__ import annotations

import argparse
import json
import pathlib
import sys

from experiments.flow_control import add_immersion_argument

#: Defaults by regime: (t_end, average_from) in D/U.
WINDOWS = {"shedding": (200.0, 120.0), "steady": (60.0, 50.0)}


def build_parser():
    p = argparse.ArgumentParser(
        prog="python -m experiments.convergence",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--re", type=float, default=100.0)
    p.add_argument("--cells", default="16,24,32,48", help="cells per D, ascending")
    p.add_argument("--t-end", type=float, default=None)
    p.add_argument("--average-from", type=float, default=None)
    p.add_argument("--out", type=pathlib.Path, required=True)
    add_immersion_argument(p)
    return p


def time_step(re: float, n: int) -> float:
    """0.3 h when the wake sheds (Re >= 60), unless that is above the combined
    stability limit (Re 100 from 48 cells/D on: the viscous number grows as 1/h); then,
    and below Re 60, 0.8 times the limit."""
    from jaxflow.config import single_cylinder

    limit = single_cylinder(re=re, cells_per_d=n, dt=1e-6).max_stable_dt
    if re >= 60 and 0.3 / n <= limit:
        return 0.3 / n
    return round(0.8 * limit, 6)


def run_one(args, n: int, t_end: float, average_from: float) -> dict:
    from experiments import simulate

    path = args.out / f"n{n}.json"
    if path.exists():
        return json.loads(path.read_text())
    argv = ["--single", "--re", f"{args.re:g}", "--domain", "30x20", "--x0", "10",
            "--cells-per-d", str(n), "--dt", repr(time_step(args.re, n)),
            "--t-end", f"{t_end:g}", "--average-from", f"{average_from:g}",
            "--json", str(path), "--no-progress"]
    if args.immersion:
        argv += ["--immersion", args.immersion]
    simulate.main(argv)
    return json.loads(path.read_text())


def table(results: dict[int, dict]) -> dict:
    """Per-resolution rows and the orders and extrapolations of their Cd."""
    from jaxflow.diagnostics import extrapolate

    cells = sorted(results)
    rows = []
    for n in cells:
        r = results[n]
        t, p = r["bodies"]["total"]["main"], r["bodies"]["pressure"]["main"]
        rows.append({"cells_per_d": n, "dt": r["config"]["dt"], "cd": t["cd_mean"],
                     "cd_pressure": p["cd_mean"], "cl_amplitude": t["cl_amplitude"],
                     "strouhal": t["strouhal"],
                     "recirculation_length": r.get("recirculation_length")})
    orders = []
    for k in range(len(rows) - 2):
        trio = rows[k : k + 3]
        h = [1.0 / r["cells_per_d"] for r in trio]
        entry = {"cells": [r["cells_per_d"] for r in trio]}
        for key in ("cd", "cd_pressure"):
            p, f0 = extrapolate(h, [r[key] for r in trio])
            entry[f"{key}_order"], entry[f"{key}_extrapolated"] = p, f0
        orders.append(entry)
    return {"rows": rows, "orders": orders}


def main(argv=None) -> dict:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        cells = sorted({int(c) for c in args.cells.split(",")})
    except ValueError:
        parser.error(f"--cells must be comma-separated integers, got {args.cells!r}")
    if min(cells) < 4 or not args.re > 0:
        parser.error("need cells per D >= 4 and --re > 0")
    t_end, average_from = WINDOWS["shedding" if args.re >= 60 else "steady"]
    t_end = args.t_end if args.t_end is not None else t_end
    average_from = args.average_from if args.average_from is not None else average_from
    if not 0 <= average_from < t_end:
        parser.error("need 0 <= --average-from < --t-end")
    args.out.mkdir(parents=True, exist_ok=True)
    results = {}
    for n in cells:
        results[n] = run_one(args, n, t_end, average_from)
        print(f"{n} cells/D done", file=sys.stderr, flush=True)
    out = table(results)
    out.update(re=args.re, t_end=t_end, average_from=average_from,
               immersion=results[cells[0]]["config"]["immersion"])
    (args.out / "convergence.json").write_text(json.dumps(out, indent=2))
    print(f"single cylinder, Re {args.re:g}, {out['immersion']}, mean over "
          f"t = {average_from:g}-{t_end:g}")
    print(f"{'cells/D':>7} {'dt':>9} {'Cd':>7} {'Cd (p)':>7} {'Cl amp':>7} {'St':>7}"
          f" {'L/D':>6}")
    for r in out["rows"]:
        lr = r["recirculation_length"]
        print(f"{r['cells_per_d']:7d} {r['dt']:9.6f} {r['cd']:7.4f} "
              f"{r['cd_pressure']:7.4f} {r['cl_amplitude']:7.4f} {r['strouhal']:7.4f} "
              f"{'' if lr is None else f'{lr:6.3f}'}")
    for o in out["orders"]:
        ext = o["cd_extrapolated"]
        print(f"cells {o['cells']}: Cd order {o['cd_order']:.2f}, Richardson "
              f"{'n/a' if ext is None else f'{ext:.4f}'}")
    return out


if __name__ == "__main__":
    main()
    sys.exit(0)
