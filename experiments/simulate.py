"""Run one flow at fixed rotation rates and report its force statistics.

    python -m experiments.simulate --preset paper --t-end 100 --t-average 40 \\
        --eps1 -2.5 --eps2 2.5 --json out.json --plot vorticity.png
    python -m experiments.simulate --t-start 80 --t-end 95 --t-average 10 \\
        --eps1 -5 --eps2 5

From rest (``--t-start 0``, the default: an impulsive start with the wake's small
cross-flow bump), or from the developed uncontrolled wake at ``--t-start`` D/U
(``jaxflow.wake``: computed once and cached), the bodies turn at the fixed rates until
``--t-end``; the statistics (per body and, with several bodies, their sum: mean Cd and
Cl, Cl amplitude, Strouhal number) are over the last ``--t-average`` D/U. The time step
is the paper's 0.0075 D/U at 24 cells per D; at another resolution, unless ``--dt``
says, ``min(0.0075 * 24 / n, 0.8 * the stability limit)`` rounded down to three
digits (``experiments.cli.default_dt``).

Writes no run folder: the table goes to stdout, the results to ``--json`` and the
final vorticity to ``--plot`` (both checked before computing). From Python:
:func:`run` with :class:`SimulateSettings` (``experiments.convergence`` does).

Fan et al. (2020): rotation rates eps = omega d / (2U), positive counter-clockwise
with y up; control cylinder 1 is the upper one (+y), 2 the lower one.
"""

from __future__ import annotations

import dataclasses
import sys
import time

import numpy as np

from agents import runfolder
from agents.settings import SettingsBase, SettingsError, require
from experiments import cli
from jaxflow import config, paper, validate
from jaxflow.envs.cylinders import PRESETS

FORCES = ("total", "pressure")
DTYPES = ("float32", "float64")


def steps(t: float, dt: float) -> int:
    """Whole solver steps in ``t`` D/U."""
    return int(round(t / dt))


@dataclasses.dataclass(frozen=True)
class SimulateSettings(SettingsBase):
    """One flow at fixed rates (the command line's options; None: the preset's)."""

    preset: str = "paper"
    single: bool = False  # the main cylinder only
    cells_per_d: int = paper.CELLS_PER_D
    re: float | None = None
    domain: tuple[float, ...] | None = None  # (length, height) in D
    x0: float | None = None  # main cylinder centre from the inlet, in D
    dt: float | None = None  # None: experiments.cli.default_dt
    immersion: str | None = None
    projections: int = 2
    dtype: str = "float32"
    main_rotation: float = 0.0
    eps1: float = 0.0
    eps2: float = 0.0
    t_start: float = 0.0  # 0: from rest; else from the developed wake there
    t_end: float = 100.0
    t_average: float = 40.0  # the statistics' window, ending at t_end
    force: str = "total"  # the printed coefficients' force (both go to the results)

    def check(self) -> None:
        cli.check_flow_fields(self)
        validate.choice("dtype", self.dtype, DTYPES, error=SettingsError)
        validate.choice("force", self.force, FORCES, error=SettingsError)
        check_window(self.t_start, self.t_end, self.t_average)

    @property
    def rates(self) -> np.ndarray:
        """One rotation rate per body."""
        rates = [self.main_rotation]
        if not self.single:
            rates += [self.eps1, self.eps2]
        return np.array(rates)

    def flow_config(self):
        """The ``FlowConfig`` (:class:`SettingsError` if refused)."""
        from jaxflow.bodies import Circle
        from jaxflow.config import PRESETS as FLOWS
        from jaxflow.config import FlowConfig

        changes = {
            "cells_per_d": self.cells_per_d,
            "dtype": self.dtype,
            "projections": self.projections,
            "max_rotation": float(np.max(np.abs(self.rates))),
            "dt": self.dt,
            **config.option_changes(self),
        }
        base = cli.build_flow(FLOWS[self.preset], changes)
        if not (self.single or self.x0 is not None):
            return base
        x0 = 4.0 if self.x0 is None else self.x0
        if self.single:
            bodies = (Circle(x0, 0.5 * base.height, 1.0, "main"),)
        else:
            dx = x0 - base.bodies[0].x
            bodies = tuple(Circle(b.x + dx, b.y, b.d, b.name) for b in base.bodies)
        name = "single" if self.single else base.name
        try:
            return FlowConfig(**{**base.__dict__, "bodies": bodies, "name": name})
        except ValueError as err:
            raise SettingsError(str(err).strip().splitlines()[0]) from None


def check_window(t_start: float, t_end: float, t_average: float) -> None:
    """A run from ``t_start`` to ``t_end`` averaged over its last ``t_average`` D/U:
    refused, with the reason, unless ``0 <= t_start < t_end`` and ``0 < t_average <=
    t_end - t_start``."""
    if t_start < 0:
        raise SettingsError(
            f"t_start must be >= 0 (0: from rest), got {t_start:g}"
        )
    if not t_end > t_start:
        raise SettingsError(
            f"t_end = {t_end:g} must be after t_start = {t_start:g}: the run would "
            "have no steps"
        )
    if not t_average > 0:
        raise SettingsError(f"t_average must be > 0, got {t_average:g}")
    if t_average > (t_end - t_start) * (1 + 1e-9):
        raise SettingsError(
            f"t_average = {t_average:g} D/U is longer than the run (t_start "
            f"{t_start:g} to t_end {t_end:g}: {t_end - t_start:g} D/U); the average "
            "is over the run's last t_average"
        )


def check_steps(t_start: float, t_end: float, t_average: float, dt: float) -> None:
    """The window on the solver's time grid of step ``dt``: a start from the wake at
    a whole number (>= 1) of steps, a run and an average of at least one step."""
    if 0 < t_start and steps(t_start, dt) < 1:
        raise SettingsError(
            f"t_start = {t_start:g} is below one time step (dt = {dt:g}): the "
            "developed wake exists at whole steps n dt, n >= 1 (t_start 0: from rest)"
        )
    if steps(t_end, dt) < 1:
        raise SettingsError(
            f"t_end = {t_end:g} is below one time step (dt = {dt:g})"
        )
    if steps(t_end, dt) - steps(t_start, dt) < 1 or steps(t_average, dt) < 1:
        raise SettingsError(
            f"the run (t_start {t_start:g} to t_end {t_end:g}) or its average "
            f"(t_average {t_average:g}) is shorter than one time step dt = {dt:g}"
        )


def check(settings: SimulateSettings):
    """Everything checkable before computing; returns ``(config, rates)``."""
    import jax

    config = settings.flow_config()
    check_steps(settings.t_start, settings.t_end, settings.t_average, config.dt)
    if settings.dtype == "float64" and not jax.config.read("jax_enable_x64"):
        raise SettingsError(
            "dtype float64 needs jax_enable_x64 (the command line sets it; from "
            "Python: jax.config.update('jax_enable_x64', True))"
        )
    if settings.t_start > 0:
        from jaxflow.wake import check_cache_dir

        check_cache_dir()
    return config, settings.rates


def run(settings: SimulateSettings, *, progress: bool = True, plot=None) -> dict:
    """Run the flow of ``settings``; the results (what ``--json`` holds).

    ``plot``: a file for the final vorticity (checked before computing).
    """
    settings = require(settings, SimulateSettings, "simulate.run(): settings")
    runfolder.check_output_file(plot, "--plot")
    config, rates = check(settings)

    from jaxflow import wake
    from jaxflow.diagnostics import coefficients, summarise

    totals, pressures = [], []

    def record(forces):
        totals.append(forces.total)
        pressures.append(forces.pressure)

    grid = config.grid
    start_text = (
        "from rest" if settings.t_start == 0 else f"from the wake at t = "
        f"{settings.t_start:g}"
    )
    print(
        f"{config.name}: {grid.nx} x {grid.ny} cells, Re {config.re:g}, "
        f"dt {config.dt:g}, rotation {rates.tolist()}, {start_text} to t = "
        f"{settings.t_end:g}",
        file=sys.stderr,
    )
    start = time.perf_counter()
    state = None
    if settings.t_start > 0:
        state = wake.developed_wake(config, settings.t_start, progress=progress)
    n_first = 0 if state is None else int(state.n)
    state = wake.run_from_rest(
        config,
        settings.t_end,
        rotation=rates,
        progress=progress,
        state=state,
        record=record,
    )
    wall = time.perf_counter() - start
    n_steps = int(state.n) - n_first
    n_average = min(steps(settings.t_average, config.dt), n_steps)
    names = [b.name for b in config.bodies]
    result = {
        "config": config.to_dict(),
        "rotation": rates.tolist(),
        "t_start": settings.t_start,
        "t_end": settings.t_end,
        "t_average": settings.t_average,
        "average_from": (int(state.n) - n_average) * config.dt,
        "steps": n_steps,
        "steps_averaged": n_average,
        "wall_time_s": wall,
        "steps_per_s": n_steps / wall,
        "bodies": {},
    }
    for label, parts in (("total", totals), ("pressure", pressures)):
        cd, cl = coefficients(np.concatenate(parts)[-n_average:])
        result["bodies"][label] = summarise(cd, cl, config.dt, names)
    if settings.single:
        from jaxflow.diagnostics import recirculation_length

        result["recirculation_length"] = recirculation_length(
            state.u, config.grid, config.bodies[0]
        )
    if plot is not None:
        from experiments.plots import plot_vorticity

        plot_vorticity(state, config, plot)
    return result


def report(result: dict, force: str = "total") -> None:
    """The table of :func:`run`'s results on stdout."""
    shown = result["bodies"][force]
    print(
        f"{'body':>10} {'Cd mean':>9} {'Cl mean':>9} {'Cl amp':>8} {'St':>7}"
        f"   ({force} force, t >= {result['average_from']:.6g})"
    )
    for name in shown:  # the bodies, then "all": their sum (several bodies)
        s = shown[name]
        print(
            f"{name:>10} {s['cd_mean']:9.4f} {s['cl_mean']:9.4f} "
            f"{s['cl_amplitude']:8.4f} {s['strouhal']:7.4f}"
        )
    n, wall = result["steps"], result["wall_time_s"]
    print(f"{n} steps in {wall:.1f} s ({n / wall:.0f} steps/s, compile included)")
    if "recirculation_length" in result:
        print(f"recirculation length {result['recirculation_length']:.3f} D")


def build_parser():
    p = cli.make_parser("python -m experiments.simulate", __doc__)
    cli.add_flow_arguments(p, presets=PRESETS)
    g = p.add_argument_group("bodies and rates")
    g.add_argument(
        "--single",
        action="store_true",
        help="main cylinder only (no control cylinders)",
    )
    g.add_argument(
        "--x0",
        type=float,
        default=None,
        help="main cylinder centre from the inlet, in D (default 4)",
    )
    g.add_argument("--main-rotation", type=float, default=0.0, help="main cylinder")
    g.add_argument(
        "--eps1", type=float, default=0.0, help="control cylinder 1 (upper, +y)"
    )
    g.add_argument(
        "--eps2", type=float, default=0.0, help="control cylinder 2 (lower, -y)"
    )
    g = p.add_argument_group("time window (D/U)")
    g.add_argument(
        "--t-start",
        type=float,
        default=0.0,
        help="where the rates start: 0 from rest, else from the developed wake there "
        "(cached)",
    )
    g.add_argument("--t-end", type=float, default=100.0, help="where the run ends")
    g.add_argument(
        "--t-average",
        type=float,
        default=40.0,
        help="length of the averaging window, ending at --t-end",
    )
    g = p.add_argument_group("numerics and output")
    g.add_argument(
        "--dtype", choices=DTYPES, default="float32", help="floating-point precision"
    )
    g.add_argument(
        "--projections",
        type=int,
        choices=[1, 2],
        default=2,
        help="pressure solves per step (2: Lily-Pad's Heun)",
    )
    g.add_argument(
        "--force",
        choices=FORCES,
        default="total",
        help="which force the printed coefficients use (both go to --json)",
    )
    g.add_argument(
        "--json", type=cli.path, default=None, metavar="PATH",
        help="also write the results to PATH",
    )
    g.add_argument(
        "--plot",
        type=cli.path,
        default=None,
        metavar="PATH",
        help="save a vorticity picture of the final flow",
    )
    g.add_argument(
        "--no-progress", action="store_true", help="no progress bars (logs, CI)"
    )
    return p


def build_settings(args) -> SimulateSettings:
    return SimulateSettings(
        preset=args.preset,
        single=args.single,
        cells_per_d=args.cells_per_d,
        re=args.re,
        domain=args.domain,
        x0=args.x0,
        dt=args.dt,
        immersion=args.immersion,
        projections=args.projections,
        dtype=args.dtype,
        main_rotation=args.main_rotation,
        eps1=args.eps1,
        eps2=args.eps2,
        t_start=args.t_start,
        t_end=args.t_end,
        t_average=args.t_average,
        force=args.force,
    )


def main(argv=None) -> dict:
    parser = build_parser()
    args = parser.parse_args(argv)
    with cli.errors(parser):
        runfolder.check_output_file(args.json, "--json")
        runfolder.check_output_file(args.plot, "--plot")
        settings = build_settings(args)
        if settings.dtype == "float64":
            import jax

            jax.config.update("jax_enable_x64", True)
        check(settings)  # before computing: the flow, the window, the cache folder
        result = run(settings, progress=not args.no_progress, plot=args.plot)
        report(result, settings.force)
        runfolder.write_output_json(args.json, result)
    return result


if __name__ == "__main__":
    main()
