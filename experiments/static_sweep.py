"""The static-control sweep: constant (eps1, eps2) on a grid, as the paper's 169 tows.

    python -m experiments.static_sweep --preset paper
    python -m experiments.static_sweep --resume runs/sweep-paper

Fan et al. (2020) §3.1, Fig. 2: the mean drag and lift of the main cylinder over a
13 x 13 grid of constant rotation rates. Each point starts from the developed wake
(``--t-start``, 80 D/U, cached), runs ``--t-settle`` D/U to let the wake adjust, then
averages over ``--t-average`` D/U. Points run as vmapped batches of ``--batch`` flows;
every finished batch is appended to ``table.csv`` at once and recorded in the run's
manifest, so a sweep that is stopped continues with ``--resume DIR`` where it stopped
(``--batch``, ``--chunk`` and ``--no-plot`` may differ there; a resume of a finished
sweep rewrites its summary and figure and computes nothing). The time step is the
paper's 0.0075 D/U at 24 cells per D, elsewhere (unless ``--dt`` says) the learning
commands' (``experiments.cli.default_dt`` with their 0.12 D/U control interval), so
that they find this sweep as the reference of their flow.

The run folder (default ``runs/sweep-<preset>``, where the learning commands look for
their reference): ``config.json`` (the run's manifest, with the swept ``flow`` and the
window ``n``, ``eps_max``, ``t_start``, ``t_settle``, ``t_average``), ``table.csv``,
``summary.json`` (Cd0, the best static point Cd* and its eps, the eta curve along eps1 =
-eps2 and its maximum) and ``sweep.png`` (Cd and Cl maps with the Cl = 0 contour and a
star at eps = 0, and eta).
"""

from __future__ import annotations

import csv
import dataclasses
import json
import math
import os
import pathlib
import sys
import time

import numpy as np

from agents import runfolder
from agents.settings import SettingsBase, SettingsError
from experiments import cli
from jaxflow import config, files, paper, validate
from jaxflow.envs.cylinders import PRESETS

COMMAND = "experiments.static_sweep"
TABLE = "table.csv"
SUMMARY = "summary.json"
FIGURE = "sweep.png"
COLUMNS = [
    "eps1",
    "eps2",
    "cd_mean",
    "cd_std",
    "cl_mean",
    "cl_std",
    "cdp_mean",
    "clp_mean",
]
#: Largest |eps| the flows are built for (FlowConfig.max_rotation of the presets).
EPS_LIMIT = 5.0
#: Rough device memory of one flow of a vmapped batch, in arrays of the grid's size
#: (state, masks, the pressure solve's and the step's temporaries).
ARRAYS_PER_FLOW = 64


@dataclasses.dataclass(frozen=True)
class SweepSettings(SettingsBase):
    """What the sweep measures (``--batch`` and ``--chunk`` only say how)."""

    preset: str = "paper"
    cells_per_d: int = paper.CELLS_PER_D
    re: float | None = None
    domain: tuple[float, ...] | None = None  # (length, height) in D
    immersion: str | None = None
    dt: float | None = None  # None: experiments.cli.default_dt
    projections: int | None = None  # None: the FlowConfig default
    n: int = 13
    eps_max: float = paper.EPS_MAX
    # A zoomed sweep: n points over each range instead of [-eps_max, eps_max].
    eps1_range: tuple[float, float] | None = None
    eps2_range: tuple[float, float] | None = None
    t_start: float = paper.T_START
    t_settle: float = paper.T_SETTLE
    t_average: float = 10.0

    def check(self) -> None:
        cli.check_flow_fields(self)
        zoomed = self.eps1_range is not None or self.eps2_range is not None
        if zoomed and self.n < 2:
            raise SettingsError(f"n must be >= 2 on a zoomed sweep, got {self.n}")
        if not zoomed and (self.n < 1 or self.n % 2 == 0):
            raise SettingsError(
                f"n must be an odd integer >= 1 (the grid must hold eps = 0 for Cd0), "
                f"got {self.n}"
            )
        validate.number("eps_max", self.eps_max, error=SettingsError)
        if not 0 <= self.eps_max <= EPS_LIMIT:
            raise SettingsError(
                f"eps_max must be in [0, {EPS_LIMIT:g}] (the flows' largest rotation "
                f"rate), got {self.eps_max:g}"
            )
        for name in ("eps1_range", "eps2_range"):
            r = getattr(self, name)
            if r is not None and not (
                len(r) == 2 and -self.eps_max <= r[0] < r[1] <= self.eps_max
            ):
                raise SettingsError(
                    f"{name} must be LO < HI within [-eps_max, eps_max] = "
                    f"[{-self.eps_max:g}, {self.eps_max:g}], got {r}"
                )
        cli.check_point_window(self)

    def points(self) -> np.ndarray:
        """The swept (eps1, eps2) pairs (:func:`grid_points`)."""
        return grid_points(self.n, self.eps_max, self.eps1_range, self.eps2_range)

    def flow_config(self):
        """The swept flow (its ``max_rotation`` is ``eps_max``); SettingsError if
        refused."""
        from jaxflow.config import PRESETS as FLOWS

        changes = {
            "cells_per_d": self.cells_per_d,
            "max_rotation": self.eps_max,
            "dt": self.dt,
            **config.option_changes(self),
        }
        if self.projections is not None:
            changes["projections"] = self.projections
        # the learning commands' step (a whole number per control interval), so
        # that their flow is this sweep's and they find it as their reference
        return cli.build_flow(FLOWS[self.preset], changes, interval=paper.ACTION_DT)

    def window_steps(self, dt: float) -> tuple[int, int]:
        """``(n_settle, n_average)`` solver steps; the start and the average refused
        off the time grid (below one step)."""
        return cli.point_window_steps(self, dt)


def grid_points(n: int, eps_max: float, eps1_range=None, eps2_range=None) -> np.ndarray:
    """All (eps1, eps2) pairs, eps1 varying slowest: ``(n * n, 2)`` (n = 1: eps = 0,
    not linspace's lone -eps_max). A range ``(lo, hi)`` replaces ``[-eps_max,
    eps_max]`` on its axis (a zoomed sweep, e.g. around the drag optimum's corner)."""
    e = np.linspace(-eps_max, eps_max, n) if n > 1 else np.zeros(1)
    a1 = e if eps1_range is None else np.linspace(*eps1_range, n)
    a2 = e if eps2_range is None else np.linspace(*eps2_range, n)
    e1, e2 = np.meshgrid(a1, a2, indexing="ij")
    return np.stack([e1.ravel(), e2.ravel()], axis=1)


def point_key(eps1, eps2) -> tuple[float, float]:
    return (round(float(eps1), 6), round(float(eps2), 6))


def same_flow(stored: dict, current: dict) -> bool:
    """Whether a stored flow (a run folder's ``flow``) is the flow about to run.

    Flow-config fields added since the folder was written compare at their defaults,
    so a newer version of the code can still resume an older sweep (the numerics'
    scheme version is checked by the run protocol).
    """
    from jaxflow.config import FlowConfig

    defaults = {
        f.name: f.default
        for f in dataclasses.fields(FlowConfig)
        if f.default is not dataclasses.MISSING
    }
    base = json.loads(json.dumps(defaults))
    a, b = json.loads(json.dumps(stored)), json.loads(json.dumps(current))
    return {**base, **a} == {**base, **b}


def columns(config) -> list[str]:
    """The table's columns: the main cylinder's statistics, then (several bodies) each
    other body's mean Cd and the bodies' summed mean Cd and Cl (issue 9: where the
    momentum goes)."""
    if len(config.bodies) < 2:
        return list(COLUMNS)
    return COLUMNS + [f"cd_{b.name}" for b in config.bodies[1:]] + ["cd_all", "cl_all"]


def read_table(path: pathlib.Path) -> list[dict]:
    """The rows of a sweep's ``table.csv`` ([] if there is none)."""
    path = pathlib.Path(path)
    if not path.exists():
        return []
    with path.open() as f:
        return [{k: float(v) for k, v in row.items()} for row in csv.DictReader(f)]


def read_table_checked(path: pathlib.Path, fields: list[str]) -> list[dict]:
    """The rows of a table a resume continues: ``ValueError`` on anything but whole
    rows of finite numbers under the header ``fields`` (a truncated last line, another
    sweep's columns)."""
    text = pathlib.Path(path).read_text()
    if not text.endswith("\n"):
        raise ValueError("its last line is cut off")
    reader = csv.DictReader(text.splitlines())
    if reader.fieldnames != fields:
        raise ValueError(f"columns {reader.fieldnames}, expected {fields}")
    rows = []
    for k, row in enumerate(reader, start=2):
        if None in row or any(v is None for v in row.values()):
            raise ValueError(f"line {k} has {len(row)} fields")
        values = {c: float(v) for c, v in row.items()}
        if not all(math.isfinite(v) for v in values.values()):
            raise ValueError(f"line {k} is not finite")
        rows.append(values)
    return rows


def append_rows(path: pathlib.Path, rows: list[dict], fields=COLUMNS):
    new = not path.exists()
    with path.open("a", newline="") as f:
        w = csv.DictWriter(f, fieldnames=fields)
        if new:
            w.writeheader()
        for row in rows:
            w.writerow({k: f"{row[k]:.8g}" for k in fields})
        f.flush()
        os.fsync(f.fileno())


def flow_bytes(config) -> int:
    """About the device memory one flow of a batch needs."""
    grid = config.grid
    itemsize = 8 if config.dtype == "float64" else 4
    return ARRAYS_PER_FLOW * (grid.nx + 1) * (grid.ny + 1) * itemsize


def make_batch_runner(config, n_settle: int, n_average: int, chunk: int):
    """``run(wake, rotations) -> stats`` for a batch of constant rotations.

    Every flow of the batch starts from ``wake``; returns per flow the mean and standard
    deviation of the main cylinder's Cd and Cl (total force) and the mean pressure-only
    Cd, Cl over the ``n_average`` steps after ``n_settle`` steps.
    """
    import jax
    import jax.numpy as jnp

    from jaxflow.solver import Forces, check_finite, make_rollout

    if n_average < 1 or n_settle < 0:
        raise ValueError(
            f"need n_average >= 1 and n_settle >= 0 steps, got {n_average}, {n_settle}"
        )
    total = n_settle + n_average
    rollouts = {}

    def rollout(n):
        if n not in rollouts:
            rollouts[n] = jax.jit(jax.vmap(make_rollout(config, n)))
        return rollouts[n]

    def run(wake, rotations, on_progress=None):
        b = rotations.shape[0]
        states = jax.tree.map(lambda x: jnp.stack([x] * b), wake)
        rot = jnp.asarray(rotations, wake.u.dtype)
        sums = np.zeros((b, 6))  # cd, cd^2, cl, cl^2, cd pressure, cl pressure
        per_body = np.zeros((b, len(config.bodies), 2))  # (cd, cl) of each body
        done = 0
        while done < total:
            n = min(chunk, total - done)
            t0 = float(wake.t) + done * config.dt
            states, forces = rollout(n)(states, rot)
            f = jax.device_get(forces)
            for k in range(b):
                check_finite(Forces(f.total[k], f.pressure[k]), t0, config.dt)
            keep = np.arange(done, done + n) >= n_settle
            if keep.any():
                cd = 2 * f.total[:, keep, 0, 0]
                cl = 2 * f.total[:, keep, 0, 1]
                sums[:, 0] += cd.sum(1)
                sums[:, 1] += (cd**2).sum(1)
                sums[:, 2] += cl.sum(1)
                sums[:, 3] += (cl**2).sum(1)
                sums[:, 4] += 2 * f.pressure[:, keep, 0, 0].sum(1)
                sums[:, 5] += 2 * f.pressure[:, keep, 0, 1].sum(1)
                per_body += 2 * f.total[:, keep].sum(1)
            done += n
            if on_progress:
                on_progress(n)
        m = sums / n_average
        mb = per_body / n_average
        stats = {
            "cd_mean": m[:, 0],
            "cd_std": np.sqrt(np.maximum(m[:, 1] - m[:, 0] ** 2, 0)),
            "cl_mean": m[:, 2],
            "cl_std": np.sqrt(np.maximum(m[:, 3] - m[:, 2] ** 2, 0)),
            "cdp_mean": m[:, 4],
            "clp_mean": m[:, 5],
        }
        if len(config.bodies) > 1:
            for k, body in enumerate(config.bodies[1:], start=1):
                stats[f"cd_{body.name}"] = mb[:, k, 0]
            stats["cd_all"] = mb[..., 0].sum(1)
            stats["cl_all"] = mb[..., 1].sum(1)
        return stats

    return run


def summarise(
    rows: list[dict], eps_max: float, d_ratio: float = paper.D_RATIO,
    c_f: float = paper.TANK_C_F
) -> dict:
    """Cd0, the best static point and the eta curve along eps1 = -eps2 (eps2 >= 0),
    with eta = (Cd0 - Cd) - C_f (pi d / D)(|eps1|^3 + |eps2|^3) (Fan et al. 2020)."""
    e1 = np.array([r["eps1"] for r in rows])
    e2 = np.array([r["eps2"] for r in rows])
    cd = np.array([r["cd_mean"] for r in rows])
    tol = 1e-9 * max(eps_max, 1.0)
    at_rest = (np.abs(e1) < tol) & (np.abs(e2) < tol)
    # a zoomed sweep may not hold eps = 0: no Cd0, so no eta either
    cd0 = float(cd[at_rest][0]) if at_rest.any() else float("nan")
    best = int(np.argmin(cd))
    diag = (np.abs(e1 + e2) < tol) & (e2 >= -tol) & at_rest.any()
    order = np.argsort(e2[diag])
    eps = e2[diag][order]
    cd_diag = cd[diag][order]
    eta = (cd0 - cd_diag) - c_f * np.pi * d_ratio * 2 * np.abs(eps) ** 3
    k = int(np.argmax(eta)) if eta.size else None
    return {
        "cd0": cd0 if math.isfinite(cd0) else None,
        "best": {
            "eps1": float(e1[best]),
            "eps2": float(e2[best]),
            "cd": float(cd[best]),
            "cl": float(rows[best]["cl_mean"]),
            # the bodies' summed drag there (None for one body or an old table)
            "cd_all": rows[best].get("cd_all"),
        },
        "negative_drag_points": int((cd < 0).sum()),
        "eta_curve": {
            "eps2": eps.tolist(),
            "cd": cd_diag.tolist(),
            "eta": eta.tolist(),
        },
        "eta_max": None if k is None else {"eps2": float(eps[k]), "eta": float(eta[k])},
        "c_f": float(c_f),
    }


def plot(rows: list[dict], summary: dict, path: pathlib.Path, title: str):
    from experiments.plots import pyplot

    plt = pyplot()

    table = {(r["eps1"], r["eps2"]): r for r in rows}
    keys = sorted(table)
    # each axis its own values: a zoomed sweep's two ranges differ
    e1 = np.unique([k[0] for k in keys])
    e2 = np.unique([k[1] for k in keys])
    cd = np.full((e1.size, e2.size), np.nan)
    cl = np.full_like(cd, np.nan)
    for (a, b), r in table.items():
        i, j = np.searchsorted(e1, a), np.searchsorted(e2, b)
        cd[i, j], cl[i, j] = r["cd_mean"], r["cl_mean"]
    fig, axes = plt.subplots(1, 3, figsize=(15, 4.4))
    for ax, field, label in ((axes[0], cd, "mean Cd"), (axes[1], cl, "mean Cl")):
        im = ax.contourf(e1, e2, field.T, levels=20, cmap="viridis")
        fig.colorbar(im, ax=ax, label=label)
        if summary["cd0"] is not None:
            ax.plot(0, 0, marker="*", color="w", markersize=14, markeredgecolor="k")
        ax.set_xlabel("eps1 (upper cylinder)")
        ax.set_ylabel("eps2 (lower cylinder)")
        ax.set_aspect("equal")
    if np.nanmin(cl) < 0 < np.nanmax(cl):
        axes[1].contour(e1, e2, cl.T, levels=[0.0], colors="w", linestyles="--")
    cd0 = summary["cd0"]
    axes[0].set_title(
        f"{title}: mean Cd" + ("" if cd0 is None else f" (Cd0 = {cd0:.3f})")
    )
    axes[1].set_title("mean Cl, Cl = 0 dashed")
    curve = summary["eta_curve"]
    axes[2].plot(curve["eps2"], curve["eta"], "o-")
    axes[2].set_xlabel("eps2 = -eps1")
    axes[2].set_ylabel("eta")
    axes[2].axhline(0, color="0.6", lw=0.8)
    axes[2].set_title("power gain efficiency along eps1 = -eps2")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def build_parser():
    p = cli.make_parser("python -m experiments.static_sweep", __doc__)
    cli.add_flow_arguments(p, presets=PRESETS)
    g = p.add_argument_group("sweep")
    g.add_argument(
        "--projections",
        type=int,
        choices=[1, 2],
        default=None,
        help="pressure solves per step (default: the FlowConfig default, 2)",
    )
    g.add_argument(
        "--n",
        type=int,
        default=13,
        help="points per axis, odd (the grid holds eps = 0 for Cd0)",
    )
    g.add_argument(
        "--eps-max",
        type=float,
        default=paper.EPS_MAX,
        help=f"the grid spans [-eps_max, eps_max]^2 (<= {EPS_LIMIT:g})",
    )
    for axis in (1, 2):
        g.add_argument(
            f"--eps{axis}-range",
            type=cli.interval,
            default=None,
            metavar="LO:HI",
            help=f"a zoomed sweep: --n points over LO..HI on eps{axis} (default: "
            "-eps_max..eps_max); Cd0 and the eta curve then come only from points "
            "the grid holds",
        )
    cli.add_point_window_arguments(g)
    g.add_argument(
        "--batch",
        type=cli.positive_int,
        default=4,
        help="flows per vmapped batch (at most the points; may differ on --resume)",
    )
    g.add_argument(
        "--chunk",
        type=cli.positive_int,
        default=400,
        help="solver steps per jit call (may differ on --resume)",
    )
    g.add_argument("--no-plot", action="store_true", help="no sweep.png")
    cli.add_run_arguments(p, run_dir_default="runs/sweep-<preset>")
    return p


#: Options that say how, not what: free beside --resume (kept as stored unless typed).
FREE = ("batch", "chunk", "no_plot")


def build_settings(args) -> SweepSettings:
    """The sweep's settings, its flow and window checked (SettingsError, one line)."""
    s = SweepSettings(
        preset=args.preset,
        cells_per_d=args.cells_per_d,
        re=args.re,
        domain=args.domain,
        immersion=args.immersion,
        dt=args.dt,
        projections=args.projections,
        n=args.n,
        eps_max=args.eps_max,
        eps1_range=args.eps1_range,
        eps2_range=args.eps2_range,
        t_start=args.t_start,
        t_settle=args.t_settle,
        t_average=args.t_average,
    )
    s.window_steps(s.flow_config().dt)
    return s


def default_dir(args, settings: SweepSettings) -> pathlib.Path:
    """``runs/sweep-<preset>``: where ``flow_reference.sweep_reference`` looks."""
    return pathlib.Path("runs") / f"sweep-{settings.preset}"


def _stored_rows(run: runfolder.Run, config, points) -> list[dict]:
    """The rows a resumed sweep holds: read through the manifest (a missing or
    unreadable table with points recorded done is one line naming it), on the grid."""
    path = run.file(TABLE)
    fields = columns(config)
    if run.done == 0 and not (path.is_file() and path.stat().st_size > 0):
        return []
    rows = run.require(TABLE, reader=lambda p: read_table_checked(p, fields))
    grid = {point_key(*p) for p in points}
    seen = set()
    for r in rows:
        key = point_key(r["eps1"], r["eps2"])
        if key not in grid or key in seen:
            raise runfolder.RunError(
                f"--resume {run.path}: {path} holds eps = {key}, "
                f"{'twice' if key in seen else 'not a point of this grid'}; restore "
                "it or start a new run"
            )
        seen.add(key)
    if len(rows) < run.done:
        raise runfolder.RunError(
            f"--resume {run.path}: the manifest records {run.done} points done but "
            f"{path} holds {len(rows)}; restore it or start a new run"
        )
    return rows


def run_sweep(prep: cli.Prepared) -> dict:
    """The sweep of a prepared command line (new or resumed)."""
    from tqdm.auto import tqdm

    from jaxflow import wake

    args, s = prep.args, prep.settings
    config = s.flow_config()
    n_settle, n_average = s.window_steps(config.dt)
    points = s.points()
    batch = min(args.batch, len(points))
    runfolder.check_memory(
        batch * flow_bytes(config),
        f"--batch {batch} flows x ({config.grid.nx} x {config.grid.ny} cells)",
    )
    wake.check_cache_dir()
    flow = config.to_dict()
    rows, wall_before = [], 0.0
    if prep.resumed:
        stored_flow = prep.run.manifest.get("flow")
        if not isinstance(stored_flow, dict) or not same_flow(stored_flow, flow):
            raise runfolder.RunError(
                f"--resume {prep.path}: the stored sweep's flow differs from the one "
                "this version builds from its options; start a new run"
            )
        rows = _stored_rows(prep.run, config, points)
        wall_before = float(prep.run.state.get("wall_s", 0.0))
    extra = {
        "flow": flow,
        "n": s.n,
        "eps_max": s.eps_max,
        "eps1_range": s.eps1_range,
        "eps2_range": s.eps2_range,
        "t_start": s.t_start,
        "t_settle": s.t_settle,
        "t_average": s.t_average,
    }
    out = prep.path
    table_path = out / TABLE
    done = {point_key(r["eps1"], r["eps2"]) for r in rows}
    todo = np.array([p for p in points if point_key(*p) not in done]).reshape(-1, 2)
    run = prep.start(total=len(points), unit="points", extra=extra)
    with run:
        if prep.resumed and not len(todo):
            print(
                f"{out}: the sweep is finished ({len(points)} points); rewriting "
                f"{SUMMARY}{'' if args.no_plot else ' and ' + FIGURE} from its table",
                file=sys.stderr,
            )
        else:
            print(
                f"{config.name}: {len(points)} points, {len(rows)} done, "
                f"{n_settle + n_average} steps each (dt {config.dt:g}), batches of "
                f"{batch} -> {out}",
                file=sys.stderr,
            )
        start = time.perf_counter()
        if len(todo):
            state0 = wake.developed_wake(
                config, s.t_start, progress=not args.no_progress
            )
            runner = make_batch_runner(config, n_settle, n_average, args.chunk)
            bar = tqdm(
                total=len(todo) * (n_settle + n_average),
                unit="step",
                disable=args.no_progress,
                desc="sweep",
            )
            for b0 in range(0, len(todo), batch):
                eps = todo[b0 : b0 + batch]
                pad = batch - len(eps)  # keep one compiled batch shape
                padded = np.concatenate([eps, np.repeat(eps[-1:], pad, axis=0)])
                rot = np.concatenate([np.zeros((batch, 1)), padded], axis=1)
                k = len(eps)
                stats = runner(state0, rot, lambda n, k=k: bar.update(n * k))
                new = [
                    {
                        "eps1": float(e[0]),
                        "eps2": float(e[1]),
                        **{c: float(v[i]) for c, v in stats.items()},
                    }
                    for i, e in enumerate(eps)
                ]
                append_rows(table_path, new, columns(config))
                rows.extend(new)
                run.progress(
                    len(rows),
                    files=[TABLE],
                    wall_s=wall_before + time.perf_counter() - start,
                )
            bar.close()
        wall = time.perf_counter() - start
        d_ratio = config.bodies[1].d / config.bodies[0].d
        c_f = paper.skin_friction_coefficient(config.re * d_ratio)
        summary = summarise(rows, s.eps_max, d_ratio, c_f)
        summary["wall_time_s_this_run"] = wall
        summary["wall_time_s_total"] = wall_before + wall
        summary["points_this_run"] = int(len(todo))
        files.atomic_write(out / SUMMARY, json.dumps(summary, indent=2))
        if not args.no_plot:
            plot(rows, summary, out / FIGURE, config.name)
        run.finish(done=len(rows), wall_s=wall_before + wall)
    b = summary["best"]
    if b["cd_all"] is not None:
        print(f"at the best point the bodies' summed Cd is {b['cd_all']:.4f}")
    cd0 = summary["cd0"]
    cd0_text = "not in the grid" if cd0 is None else f"{cd0:.4f}"
    print(
        f"Cd0 = {cd0_text}; best static point Cd* = {b['cd']:.4f} at "
        f"eps1 = {b['eps1']:g}, eps2 = {b['eps2']:g} (Cl {b['cl']:.3f}); "
        f"{summary['negative_drag_points']} points with negative drag"
    )
    if summary["eta_max"]:
        print(
            f"eta max = {summary['eta_max']['eta']:.4f} at eps2 = -eps1 = "
            f"{summary['eta_max']['eps2']:g}"
        )
    print(
        f"{len(todo)} points in {wall:.0f} s; {out / SUMMARY}"
        f"{'' if args.no_plot else ', ' + str(out / FIGURE)}"
    )
    return summary


def main(argv=None) -> dict:
    parser = build_parser()
    with cli.errors(parser):
        prep = cli.prepare(
            parser,
            argv,
            COMMAND,
            build=build_settings,
            default_dir=default_dir,
            free=FREE,
            outputs=("json",),
        )
        if prep.resumed:  # the free options keep their stored values unless typed
            typed = runfolder.typed_options(parser, prep.argv)
            for dest in FREE:
                if dest not in typed and dest in prep.run.options:
                    setattr(prep.args, dest, prep.run.options[dest])
        summary = run_sweep(prep)
        runfolder.write_output_json(prep.args.json, summary)
    return summary


if __name__ == "__main__":
    main()
