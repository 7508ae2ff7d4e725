"""The static-control sweep: constant (eps1, eps2) on a grid, as the paper's 169 tows.

    python -m experiments.static_sweep --preset paper --out runs/sweep-paper

Fan et al. (2020) §3.1, Fig. 2: the mean drag and lift of the main cylinder over a
13 x 13 grid of constant rotation rates. Each point starts from the developed wake
(t = 80, cached), runs ``--t-settle`` D/U to let the wake adjust, then averages over
``--t-average`` D/U. Points run as vmapped batches; every finished batch is appended to
``table.csv`` at once, so a sweep that is killed continues where it stopped.

Outputs in the run folder: ``config.json``, ``table.csv``, ``summary.json`` (Cd0, the
best static point Cd* and its eps, the eta curve along eps1 = -eps2 and its maximum) and
``sweep.png`` (Cd and Cl maps with the Cl = 0 contour and a star at eps = 0, and eta).
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import os
import pathlib
import sys
import time

import numpy as np

from experiments.flow_control import add_immersion_argument
from jaxflow.envs.cylinders import skin_friction_coefficient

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
#: The tank's C_f (Fan et al. 2020): 0.027 / Re_d^(1/7) at Re_d = 1270. The sweep's
#: eta uses the same formula at the swept flow's Re_d unless told otherwise.
C_F_TANK = 0.0097


def build_parser():
    p = argparse.ArgumentParser(
        prog="python -m experiments.static_sweep",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--preset", choices=["paper", "published_code"], default="paper")
    p.add_argument("--n", type=int, default=13, help="points per axis (odd keeps 0)")
    p.add_argument("--eps-max", type=float, default=5.0)
    p.add_argument("--t-start", type=float, default=80.0)
    p.add_argument("--t-settle", type=float, default=5.0)
    p.add_argument("--t-average", type=float, default=10.0)
    p.add_argument("--batch", type=int, default=4, help="flows per vmapped batch")
    p.add_argument("--chunk", type=int, default=400, help="solver steps per jit call")
    p.add_argument("--cells-per-d", type=int, default=None)
    p.add_argument("--domain", default=None, help="LxH in D")
    p.add_argument("--re", type=float, default=None)
    p.add_argument(
        "--projections",
        type=int,
        choices=[1, 2],
        default=None,
        help="pressure solves per step (default: the FlowConfig default)",
    )
    add_immersion_argument(p)
    p.add_argument("--out", type=pathlib.Path, default=None)
    p.add_argument("--no-progress", action="store_true")
    p.add_argument("--no-plot", action="store_true")
    return p


def sweep_config(args):
    from jaxflow.config import paper, published_code

    changes = {"max_rotation": args.eps_max}
    if args.cells_per_d is not None:
        changes["cells_per_d"] = args.cells_per_d
    if args.domain is not None:
        changes["length"], changes["height"] = (
            float(x) for x in args.domain.split("x")
        )
    if args.re is not None:
        changes["re"] = args.re
    if args.projections is not None:
        changes["projections"] = args.projections
    if args.immersion is not None:
        changes["immersion"] = args.immersion
    return (paper if args.preset == "paper" else published_code)(**changes)


def grid_points(n: int, eps_max: float) -> np.ndarray:
    """All (eps1, eps2) pairs, eps1 varying slowest: ``(n * n, 2)``."""
    e = np.linspace(-eps_max, eps_max, n)
    e1, e2 = np.meshgrid(e, e, indexing="ij")
    return np.stack([e1.ravel(), e2.ravel()], axis=1)


def same_sweep(stored: dict, current: dict) -> bool:
    """Whether a run folder's ``config.json`` describes the sweep about to run.

    Flow-config fields added since the folder was written compare at their defaults, so
    a newer version of the code can still resume an older sweep, unless the numerics'
    scheme version (``jaxflow.wake.SCHEME_VERSION``) differs.
    """
    import dataclasses

    from jaxflow.config import FlowConfig

    defaults = {
        f.name: f.default
        for f in dataclasses.fields(FlowConfig)
        if f.default is not dataclasses.MISSING
    }
    a, b = json.loads(json.dumps(stored)), json.loads(json.dumps(current))
    for m in (a, b):
        m["flow"] = {**json.loads(json.dumps(defaults)), **m.get("flow", {})}
        # A folder from before the wake cache's scheme version was recorded is scheme
        # 1: its rows came from other numerics, whatever its flow fields say.
        m.setdefault("scheme", 1)
    return a == b


def columns(config) -> list[str]:
    """The table's columns: the main cylinder's statistics, then (several bodies) each
    other body's mean Cd and the bodies' summed mean Cd and Cl (issue 9: where the
    momentum goes)."""
    if len(config.bodies) < 2:
        return list(COLUMNS)
    return COLUMNS + [f"cd_{b.name}" for b in config.bodies[1:]] + ["cd_all", "cl_all"]


def read_table(path: pathlib.Path) -> list[dict]:
    if not path.exists():
        return []
    with path.open() as f:
        return [{k: float(v) for k, v in row.items()} for row in csv.DictReader(f)]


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


def make_batch_runner(config, n_settle: int, n_average: int, chunk: int):
    """``run(wake, rotations) -> stats`` for a batch of constant rotations.

    Every flow of the batch starts from ``wake``; returns per flow the mean and standard
    deviation of the main cylinder's Cd and Cl (total force) and the mean pressure-only
    Cd, Cl over the ``n_average`` steps after ``n_settle`` steps.
    """
    import jax
    import jax.numpy as jnp

    from jaxflow.solver import Forces, check_finite, make_rollout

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
    rows: list[dict], eps_max: float, d_ratio: float = 0.125, c_f: float = C_F_TANK
) -> dict:
    """Cd0, the best static point and the eta curve along eps1 = -eps2 (eps2 >= 0),
    with eta = (Cd0 - Cd) - C_f (pi d / D)(|eps1|^3 + |eps2|^3) (Fan et al. 2020)."""
    e1 = np.array([r["eps1"] for r in rows])
    e2 = np.array([r["eps2"] for r in rows])
    cd = np.array([r["cd_mean"] for r in rows])
    tol = 1e-9 * max(eps_max, 1.0)
    at_rest = (np.abs(e1) < tol) & (np.abs(e2) < tol)
    cd0 = float(cd[at_rest][0]) if at_rest.any() else float("nan")
    best = int(np.argmin(cd))
    diag = (np.abs(e1 + e2) < tol) & (e2 >= -tol)
    order = np.argsort(e2[diag])
    eps = e2[diag][order]
    cd_diag = cd[diag][order]
    eta = (cd0 - cd_diag) - c_f * np.pi * d_ratio * 2 * np.abs(eps) ** 3
    k = int(np.argmax(eta)) if eta.size else None
    return {
        "cd0": cd0,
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
    e = np.unique([k[0] for k in keys])
    cd = np.full((e.size, e.size), np.nan)
    cl = np.full_like(cd, np.nan)
    for (a, b), r in table.items():
        i, j = np.searchsorted(e, a), np.searchsorted(e, b)
        cd[i, j], cl[i, j] = r["cd_mean"], r["cl_mean"]
    fig, axes = plt.subplots(1, 3, figsize=(15, 4.4))
    for ax, field, label in ((axes[0], cd, "mean Cd"), (axes[1], cl, "mean Cl")):
        im = ax.contourf(e, e, field.T, levels=20, cmap="viridis")
        fig.colorbar(im, ax=ax, label=label)
        ax.plot(0, 0, marker="*", color="w", markersize=14, markeredgecolor="k")
        ax.set_xlabel("eps1 (upper cylinder)")
        ax.set_ylabel("eps2 (lower cylinder)")
        ax.set_aspect("equal")
    if np.nanmin(cl) < 0 < np.nanmax(cl):
        axes[1].contour(e, e, cl.T, levels=[0.0], colors="w", linestyles="--")
    axes[0].set_title(f"{title}: mean Cd (Cd0 = {summary['cd0']:.3f})")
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


def main(argv=None) -> dict:
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.n < 1 or args.n % 2 == 0:
        parser.error(f"--n must be an odd integer >= 1 (the grid must hold eps = 0 "
                     f"for Cd0), got {args.n}")
    for name in ("batch", "chunk"):
        if getattr(args, name) < 1:
            parser.error(f"--{name} must be >= 1, got {getattr(args, name)}")
    finite = (args.t_average, args.t_settle, args.t_start, args.eps_max)
    if not all(math.isfinite(v) for v in finite):
        parser.error("--t-average, --t-settle, --t-start and --eps-max must be finite")
    if args.t_average <= 0 or args.t_settle < 0 or args.t_start <= 0:
        parser.error("--t-average and --t-start must be > 0, --t-settle >= 0")
    if not 0 <= args.eps_max <= 5.0:
        parser.error(f"--eps-max must be in [0, 5], got {args.eps_max}")
    try:
        config = sweep_config(args)
    except ValueError as e:
        parser.exit(2, f"{parser.prog}: error: {e}\n")
    from tqdm.auto import tqdm

    from jaxflow.wake import developed_wake

    out = args.out or pathlib.Path("runs") / f"sweep-{config.name}"
    out.mkdir(parents=True, exist_ok=True)
    from jaxflow.wake import SCHEME_VERSION

    meta = {
        "scheme": SCHEME_VERSION,
        "flow": config.to_dict(),
        "n": args.n,
        "eps_max": args.eps_max,
        "t_start": args.t_start,
        "t_settle": args.t_settle,
        "t_average": args.t_average,
    }
    meta_path = out / "config.json"
    if meta_path.exists():
        if not same_sweep(json.loads(meta_path.read_text()), meta):
            raise SystemExit(
                f"error: {out} holds a sweep with another configuration or from "
                "older numerics; choose another --out"
            )
    else:
        meta_path.write_text(json.dumps(meta, indent=2))
    table_path = out / "table.csv"
    rows = read_table(table_path)
    points = grid_points(args.n, args.eps_max)
    done = {(round(r["eps1"], 6), round(r["eps2"], 6)) for r in rows}
    todo = np.array([p for p in points if (round(p[0], 6), round(p[1], 6)) not in done])
    n_settle = int(round(args.t_settle / config.dt))
    n_average = int(round(args.t_average / config.dt))
    print(
        f"{config.name}: {len(points)} points, {len(rows)} done, "
        f"{n_settle + n_average} steps each, batches of {args.batch} -> {out}",
        file=sys.stderr,
    )
    start = time.perf_counter()
    if len(todo):
        wake = developed_wake(config, args.t_start, progress=not args.no_progress)
        run = make_batch_runner(config, n_settle, n_average, args.chunk)
        bar = tqdm(
            total=len(todo) * (n_settle + n_average),
            unit="step",
            disable=args.no_progress,
            desc="sweep",
        )
        for b0 in range(0, len(todo), args.batch):
            eps = todo[b0 : b0 + args.batch]
            pad = args.batch - len(eps)  # keep one compiled batch shape
            padded = np.concatenate([eps, np.repeat(eps[-1:], pad, axis=0)])
            rot = np.concatenate([np.zeros((args.batch, 1)), padded], axis=1)
            k = len(eps)
            stats = run(wake, rot, lambda n, k=k: bar.update(n * k))
            new = [
                {
                    "eps1": float(e[0]),
                    "eps2": float(e[1]),
                    **{k: float(v[i]) for k, v in stats.items()},
                }
                for i, e in enumerate(eps)
            ]
            append_rows(table_path, new, columns(config))
            rows.extend(new)
        bar.close()
    wall = time.perf_counter() - start
    summary_path = out / "summary.json"
    before = 0.0
    if summary_path.exists():  # a resumed sweep adds to the time already spent
        before = json.loads(summary_path.read_text()).get("wall_time_s_total", 0.0)
    d_ratio = config.bodies[1].d / config.bodies[0].d
    c_f = skin_friction_coefficient(config.re * d_ratio)
    summary = summarise(rows, args.eps_max, d_ratio, c_f)
    summary["wall_time_s_this_run"] = wall
    summary["wall_time_s_total"] = before + wall
    summary["points_this_run"] = int(len(todo))
    summary_path.write_text(json.dumps(summary, indent=2))
    if not args.no_plot:
        plot(rows, summary, out / "sweep.png", config.name)
    b = summary["best"]
    if b["cd_all"] is not None:
        print(f"at the best point the bodies' summed Cd is {b['cd_all']:.4f}")
    print(
        f"Cd0 = {summary['cd0']:.4f}; best static point Cd* = {b['cd']:.4f} at "
        f"eps1 = {b['eps1']:g}, eps2 = {b['eps2']:g} (Cl {b['cl']:.3f}); "
        f"{summary['negative_drag_points']} points with negative drag"
    )
    if summary["eta_max"]:
        print(
            f"eta max = {summary['eta_max']['eta']:.4f} at eps2 = -eps1 = "
            f"{summary['eta_max']['eps2']:g}"
        )
    print(f"{len(todo)} points in {wall:.0f} s")
    return summary


if __name__ == "__main__":
    main()
