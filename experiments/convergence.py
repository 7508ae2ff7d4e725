"""Grid convergence of the single fixed cylinder against the literature (issue 9).

    python -m experiments.convergence --re 100 --cells-per-d 16,24,32,48 \\
        --run-dir runs/conv-re100
    python -m experiments.convergence --re 40 --cells-per-d 16,24,32 \\
        --run-dir runs/conv-re40
    python -m experiments.convergence --resume runs/conv-re100

Each resolution is one ``experiments.simulate`` run (:func:`experiments.simulate.run`,
the main cylinder alone in a 30 D x 20 D domain (``--domain``), a third of its length
from the inlet, impulsive start with the wake's small cross-flow bump), written to
``RUN_DIR/nN.json`` and recorded in the run's manifest, so a stopped study continues
with ``--resume RUN_DIR`` from the resolutions it holds. Time steps: 0.3 h at Re >= 60
(shedding; VALIDATION.md's protocol) unless that is above the combined stability limit;
then, and below Re 60, 0.8 times the limit (``--dt`` sets one step for every
resolution). The statistics are over the last ``--t-average`` D/U before ``--t-end``
(by default 80 of 200 when the wake sheds, Re >= 60, else 10 of 60). The table gives
the mean Cd (total and pressure only), Cl amplitude, Strouhal number and, for a steady
wake, the recirculation length, then the observed order of each three consecutive grids
and Richardson's estimate at h = 0 from it (``jaxflow.diagnostics.observed_order``:
unequal refinement ratios are solved for, not assumed); ``RUN_DIR/convergence.json``
holds it all.

Literature: Re 100 Cd 1.33-1.36, St 0.164-0.166, Cl amplitude about 0.33 (Williamson
1996; Park et al. 1998); Re 40 Cd 1.50-1.60, L/D 2.1-2.3 (Dennis & Chang 1970;
Fornberg 1980).
"""

from __future__ import annotations

import dataclasses
import json
import pathlib
import sys

from agents import runfolder
from agents.settings import SettingsBase, SettingsError
from experiments import cli, simulate
from jaxflow import config, files, validate

COMMAND = "experiments.convergence"
RESULT = "convergence.json"
#: Defaults by regime: (t_end, t_average) in D/U.
WINDOWS = {"shedding": (200.0, 80.0), "steady": (60.0, 10.0)}
#: The single cylinder's flow (``jaxflow.config.single_cylinder``).
RE, DOMAIN = 100.0, (30.0, 20.0)


def regime(re: float) -> str:
    return "shedding" if re >= 60 else "steady"


@dataclasses.dataclass(frozen=True)
class ConvergenceSettings(SettingsBase):
    """The study: one flow at several resolutions (ascending, each once)."""

    re: float = RE
    cells_per_d: tuple[int, ...] = (16, 24, 32, 48)
    domain: tuple[float, ...] = DOMAIN  # (length, height) in D
    dt: float | None = None  # None: time_step() per resolution
    immersion: str | None = None
    t_end: float = WINDOWS["shedding"][0]
    t_average: float = WINDOWS["shedding"][1]

    def check(self) -> None:
        validate.number("re", self.re, low=0, low_open=True, error=SettingsError)
        cli.check_flow_fields(self)
        self._set("cells_per_d", tuple(sorted(set(self.cells_per_d))))
        simulate.check_window(0.0, self.t_end, self.t_average)

    def point(self, n: int) -> simulate.SimulateSettings:
        """The ``experiments.simulate`` run at ``n`` cells per D."""
        length, height = self.domain
        return simulate.SimulateSettings(
            single=True,
            re=self.re,
            cells_per_d=n,
            domain=self.domain,
            x0=length / 3,
            dt=self.dt if self.dt is not None else time_step(self.re, n, self.domain),
            immersion=self.immersion,
            t_end=self.t_end,
            t_average=self.t_average,
        )


def time_step(re: float, n: int, domain=DOMAIN) -> float:
    """0.3 h when the wake sheds (Re >= 60), unless that is above the combined
    stability limit (Re 100 from 48 cells/D on: the viscous number grows as 1/h); then,
    and below Re 60, 0.8 times the limit."""
    from jaxflow.config import single_cylinder

    length, height = domain
    limit = single_cylinder(
        re=re, cells_per_d=n, dt=1e-6, length=length, height=height, x0=length / 3
    ).max_stable_dt
    if re >= 60 and 0.3 / n <= limit:
        return 0.3 / n
    return round(0.8 * limit, 6)


def build_parser():
    p = cli.make_parser("python -m experiments.convergence", __doc__)
    cli.add_flow_arguments(p, cells="list", cells_default=(16, 24, 32, 48))
    cli.set_help(p, "cells_per_d", "cells per D, a comma list (each >= "
                 f"{config.MIN_CELLS_PER_D}; default 16,24,32,48)")
    cli.set_help(p, "re", f"Reynolds number U D / nu (default {RE:g})")
    cli.set_help(p, "domain", "domain length x height in D (default 30x20; the "
                 "cylinder a third of the length from the inlet)")
    cli.set_help(p, "dt", "one time step in D/U for every resolution (default: "
                 "0.3 h at Re >= 60 where stable, else 0.8 x the stability limit)")
    g = p.add_argument_group("time window (D/U)")
    g.add_argument(
        "--t-end",
        type=float,
        default=None,
        help="where each run ends (default 200 at Re >= 60, else 60)",
    )
    g.add_argument(
        "--t-average",
        type=float,
        default=None,
        help="length of the averaging window, ending at --t-end (default 80 at "
        "Re >= 60, else 10)",
    )
    cli.add_run_arguments(p, run_dir_default="runs/convergence-re<Re>-<time>")
    return p


def build_settings(args) -> ConvergenceSettings:
    """The study's settings, every resolution's flow and window checked."""
    re = RE if args.re is None else args.re
    validate.number("re", re, low=0, low_open=True, error=SettingsError)
    t_end, t_average = WINDOWS[regime(re)]
    s = ConvergenceSettings(
        re=re,
        cells_per_d=args.cells_per_d,
        domain=DOMAIN if args.domain is None else args.domain,
        dt=args.dt,
        immersion=args.immersion,
        t_end=t_end if args.t_end is None else args.t_end,
        t_average=t_average if args.t_average is None else args.t_average,
    )
    for n in s.cells_per_d:  # every flow before the first is computed
        simulate.check(s.point(n))
    return s


def point_file(n: int) -> str:
    return f"n{n}.json"


def _read_point(n: int):
    def reader(path: pathlib.Path) -> dict:
        data = json.loads(path.read_text())
        got = data["config"]["cells_per_d"]
        if got != n:
            raise ValueError(f"it holds a run at {got} cells per D, not {n}")
        data["bodies"]["total"]["main"]["cd_mean"]  # what table() reads is there
        return data

    return reader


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


def default_dir(args, settings: ConvergenceSettings) -> pathlib.Path:
    return cli.default_run_dir(f"convergence-re{settings.re:g}")


def run_study(prep: cli.Prepared) -> dict:
    """Every resolution of a prepared command line not yet in its folder, then the
    table."""
    s, args = prep.settings, prep.args
    held = set(prep.run.state.get("files", [])) if prep.resumed else set()
    run = prep.start(total=len(s.cells_per_d), unit="resolutions")
    results, done = {}, []
    with run:
        if prep.resumed and all(point_file(n) in held for n in s.cells_per_d):
            print(f"{prep.path}: the study is finished; rewriting {RESULT} from its "
                  "runs", file=sys.stderr)
        for n in s.cells_per_d:
            name = point_file(n)
            if name in held:
                results[n] = run.require(name, reader=_read_point(n))
            else:
                results[n] = simulate.run(s.point(n), progress=not args.no_progress)
                files.atomic_write(
                    run.file(name), json.dumps(results[n], indent=2)
                )
                print(f"{n} cells/D done", file=sys.stderr, flush=True)
            done.append(name)
            run.progress(len(done), files=done)
        out = table(results)
        out.update(re=s.re, t_end=s.t_end, t_average=s.t_average,
                   average_from=s.t_end - s.t_average,
                   immersion=results[s.cells_per_d[0]]["config"]["immersion"])
        files.atomic_write(run.file(RESULT), json.dumps(out, indent=2))
        run.finish()
    print(f"single cylinder, Re {s.re:g}, {out['immersion']}, mean over "
          f"t = {s.t_end - s.t_average:g}-{s.t_end:g}")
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
    print(f"{run.file(RESULT)}")
    return out


def main(argv=None) -> dict:
    parser = build_parser()
    with cli.errors(parser):
        prep = cli.prepare(parser, argv, COMMAND, build=build_settings,
                           default_dir=default_dir, outputs=("json",))
        out = run_study(prep)
        runfolder.write_output_json(prep.args.json, out)
    return out


if __name__ == "__main__":
    main()
    sys.exit(0)
