"""Gradient-based control beside RL: the static optimum and a closed-loop policy found
by the solver's gradient.

    python -m experiments.gradient_control static --preset paper
    python -m experiments.gradient_control windows --preset paper
    python -m experiments.gradient_control policy --preset paper --window 16 \
        --td3 runs/drag-paper-s5

``static``: Fan et al. (arXiv 2003.03419), Fig. 2 find the best constant rotation by a
13 x 13 sweep of constant-rotation runs. Here the same objective, the main cylinder's
mean Cd over ``--t-average`` D/U after ``--t-settle`` D/U from the developed wake (the
static sweep's measurement), is descended by projected Adam on (eps1, eps2) in the
box, with the gradient by reverse mode through the checkpointed rollout
(``jaxflow.control``). The run folder holds ``config.json``, ``metrics.csv`` (per
iteration: eps, Cd, gradient, wall time), ``summary.json`` (the point, its Cd, the cost
in solver-step equivalents against the sweep's) and ``gradient_static.png`` (the
objective and eps per iteration, and the path drawn on the static Cd map when a sweep
of the same flow exists: ``runs/sweep-<preset>`` or ``--reference``). The cost of an
iteration in solver-step equivalents is measured, not assumed: the wall time of one
value-and-gradient evaluation over that of the forward rollout alone, times the
rollout's steps.

``policy``: TD3's actor (2 x 256, tanh) trained on the main job's task by truncated
backpropagation through the environment over windows of ``--window`` actions
(``agents.bptt``), a gradient step after every window; the run folder
(``experiments.gradient_policy``) holds ``config.json``, ``windows.csv``,
``metrics.csv``, ``traces/``, a checkpoint (``--resume``), ``summary.json`` (episodes
and wall time to 95 % of the static reduction, against ``--td3 RUN_DIR``) and
``gradient_policy.png``.

``windows``: the norm of the window objective's gradient and the agreement between
gradients from different start states, against the window length.
"""

from __future__ import annotations

import argparse
import json
import pathlib
import sys
import time

import numpy as np


def build_parser():
    p = argparse.ArgumentParser(
        prog="python -m experiments.gradient_control",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    sub = p.add_subparsers(dest="what", required=True)
    s = sub.add_parser("static", help="the static optimum by gradient")
    s.add_argument("--preset", choices=["paper", "published_code"], default="paper")
    s.add_argument("--cells-per-d", type=int, default=None)
    s.add_argument("--t-start", type=float, default=80.0)
    s.add_argument("--t-settle", type=float, default=5.0)
    s.add_argument("--t-average", type=float, default=10.0)
    s.add_argument("--eps-max", type=float, default=5.0)
    s.add_argument("--start", type=float, nargs=2, default=[0.0, 0.0])
    s.add_argument("--iterations", type=int, default=15)
    s.add_argument("--lr", type=float, default=1.0, help="Adam step on eps")
    s.add_argument("--inner", type=int, default=16, help="steps per checkpoint")
    s.add_argument("--reference", type=pathlib.Path, default=None)
    s.add_argument("--run-dir", type=pathlib.Path, default=None)
    for name, text in (("policy", "the closed-loop policy by truncated BPTT"),
                       ("windows", "the gradient norm against the window length")):
        q = sub.add_parser(name, help=text)
        q.add_argument("--preset", choices=["paper", "published_code"],
                       default="paper")
        q.add_argument("--cells-per-d", type=int, default=None)
        q.add_argument("--t-start", type=float, default=80.0)
        q.add_argument("--t-end", type=float, default=130.0)
        q.add_argument("--eps-max", type=float, default=5.0)
        q.add_argument("--seed", type=int, default=0)
        q.add_argument("--run-dir", type=pathlib.Path, default=None)
        if name == "policy":
            q.add_argument("--window", type=int, default=16,
                           help="actions per gradient (k)")
            q.add_argument("--episodes", type=int, default=6)
            q.add_argument("--lr", type=float, default=1e-3,
                           help="Adam step on the actor")
            q.add_argument("--clip-norm", type=float, default=None)
            q.add_argument("--td3", type=pathlib.Path, default=None,
                           help="a main-job run folder to compare with")
            q.add_argument("--reference", type=pathlib.Path, default=None)
            q.add_argument("--resume", action="store_true",
                           help="continue the run in --run-dir")
        else:
            q.add_argument("--windows", type=int, nargs="+",
                           default=[1, 2, 4, 8, 16, 32, 64, 128])
            q.add_argument("--starts", type=int, default=5)
            q.add_argument("--spacing", type=int, default=40,
                           help="actions between start states")
    return p


def _sweep(flow, path=None) -> tuple[dict, list[dict]] | None:
    """The static sweep of the same flow (``flow_control.sweep_reference``): its
    summary and config, and its table."""
    from experiments.flow_control import sweep_reference
    from experiments.static_sweep import read_table

    summary = sweep_reference(flow, path)
    if summary is None:
        return None
    folder = pathlib.Path(summary["folder"])
    config = json.loads((folder / "config.json").read_text())
    return {**config, **summary}, read_table(folder / "table.csv")


def _figure(path, history, sweep, eps_max, title):
    from experiments.plots import pyplot

    plt = pyplot()

    it = [h["iteration"] for h in history]
    fig, axes = plt.subplots(1, 3, figsize=(14, 4))
    axes[0].plot(it, [h["cd"] for h in history], "o-")
    axes[0].set_xlabel("iteration")
    axes[0].set_ylabel("mean Cd (objective)")
    axes[1].plot(it, [h["eps1"] for h in history], "o-", label="ε1")
    axes[1].plot(it, [h["eps2"] for h in history], "s-", label="ε2")
    axes[1].set_xlabel("iteration")
    axes[1].legend()
    ax = axes[2]
    if sweep is not None:
        _, rows = sweep
        e1 = np.unique([r["eps1"] for r in rows])
        e2 = np.unique([r["eps2"] for r in rows])
        cd = np.full((e2.size, e1.size), np.nan)
        for r in rows:
            cd[np.searchsorted(e2, r["eps2"]), np.searchsorted(e1, r["eps1"])] = r[
                "cd_mean"
            ]
        c = ax.contourf(e1, e2, cd, levels=20, cmap="viridis")
        fig.colorbar(c, ax=ax, label="static mean Cd (sweep)")
    ax.plot([h["eps1"] for h in history], [h["eps2"] for h in history], "w.-")
    ax.plot(history[-1]["eps1"], history[-1]["eps2"], "r*", ms=12)
    ax.set_xlim(-eps_max, eps_max)
    ax.set_ylim(-eps_max, eps_max)
    ax.set_xlabel("ε1")
    ax.set_ylabel("ε2")
    fig.suptitle(title)
    fig.savefig(path, dpi=120, bbox_inches="tight")
    plt.close(fig)
    return path


def run_static(args) -> dict:
    import jax
    import jax.numpy as jnp

    from agents.checkpoint import atomic_write
    from experiments.flow_control import write_rows
    from jaxflow.config import PRESETS
    from jaxflow.control import mean_drag_objective, optimise_static
    from jaxflow.solver import make_rollout
    from jaxflow.wake import developed_wake

    changes = {} if args.cells_per_d is None else {"cells_per_d": args.cells_per_d}
    flow = PRESETS[args.preset](**changes)
    run_dir = args.run_dir or pathlib.Path("runs") / f"gradient-static-{flow.name}"
    if (run_dir / "summary.json").exists():
        raise SystemExit(f"{run_dir} already holds a run; choose another --run-dir")
    sweep = _sweep(flow, args.reference)  # before the work: a bad --reference fails
    run_dir.mkdir(parents=True, exist_ok=True)
    n_settle = int(round(args.t_settle / flow.dt))
    n_average = int(round(args.t_average / flow.dt))
    wake = developed_wake(flow, args.t_start)
    value_and_grad = mean_drag_objective(
        flow, wake, n_settle, n_average, inner=args.inner
    )
    n_steps = args.inner * -(-(n_settle + n_average) // args.inner)
    # The cost of one iteration in forward solver steps, measured.
    forward = jax.jit(make_rollout(flow, n_steps))
    rotation = jnp.zeros(3, wake.u.dtype)
    jax.block_until_ready(forward(wake, rotation))
    t0 = time.perf_counter()
    jax.block_until_ready(forward(wake, rotation))
    t_forward = time.perf_counter() - t0
    records = []

    def on_step(step):
        records.append(
            {
                "iteration": step.iteration,
                "eps1": float(step.eps[0]),
                "eps2": float(step.eps[1]),
                "cd": step.cd,
                "grad1": float(step.grad[0]),
                "grad2": float(step.grad[1]),
                "wall_s": step.wall_s,
            }
        )
        write_rows(run_dir / "metrics.csv", records)
        print(
            f"iteration {step.iteration}: eps ({step.eps[0]:+.3f}, "
            f"{step.eps[1]:+.3f}), Cd {step.cd:.4f}, grad ({step.grad[0]:+.3f}, "
            f"{step.grad[1]:+.3f}), {step.wall_s:.1f} s",
            flush=True,
        )

    config = {
        "settings": {k: (str(v) if isinstance(v, pathlib.Path) else v)
                     for k, v in vars(args).items()},
        "flow": flow.to_dict(),
        "n_settle": n_settle,
        "n_average": n_average,
        "rollout_steps": n_steps,
    }
    atomic_write(run_dir / "config.json", json.dumps(config, indent=2).encode())
    history = optimise_static(
        value_and_grad,
        args.eps_max,
        start=tuple(args.start),
        iterations=args.iterations,
        learning_rate=args.lr,
        on_step=on_step,
    )
    # Iteration 1 compiles; the steady cost is the median of the others.
    steady = float(np.median([h.wall_s for h in history[1:]] or [history[0].wall_s]))
    per_iteration = n_steps * steady / t_forward
    best = min(records, key=lambda r: r["cd"])
    summary = {
        "point": [best["eps1"], best["eps2"]],
        "cd": best["cd"],
        "final": [records[-1]["eps1"], records[-1]["eps2"]],
        "iterations": len(records),
        "forward_steps_per_iteration": n_steps,
        "gradient_over_forward_time": steady / t_forward,
        "solver_step_equivalents": per_iteration * len(records),
        "forward_wall_s": t_forward,
    }
    if sweep is not None:
        ref, rows = sweep
        steps_per_point = int(round(ref["t_settle"] / flow.dt)) + int(
            round(ref["t_average"] / flow.dt)
        )
        summary["sweep"] = {
            "folder": ref["folder"],
            "best": ref["best"],
            "points": len(rows),
            "solver_steps": len(rows) * steps_per_point,
            "points_169_solver_steps": 169 * steps_per_point,
        }
    atomic_write(run_dir / "summary.json", json.dumps(summary, indent=2).encode())
    fig = _figure(
        run_dir / "gradient_static.png",
        records,
        sweep,
        args.eps_max,
        f"static optimum by gradient, {flow.name}",
    )
    print(f"best point eps = ({best['eps1']:+.3f}, {best['eps2']:+.3f}), Cd "
          f"{best['cd']:.4f}, after {len(records)} iterations")
    print(f"cost: {summary['solver_step_equivalents']:.0f} solver-step equivalents "
          f"({summary['gradient_over_forward_time']:.2f} x a forward rollout of "
          f"{n_steps} steps per iteration)")
    if sweep is not None:
        s = summary["sweep"]
        print(f"sweep: best eps ({s['best']['eps1']:+.2f}, {s['best']['eps2']:+.2f}), "
              f"Cd {s['best']['cd']:.4f}, {s['points']} points = {s['solver_steps']} "
              f"solver steps (169 points: {s['points_169_solver_steps']})")
    print(f"run folder {run_dir}, figure {fig}")
    return summary


def _policy_settings(args):
    from experiments.gradient_policy import PolicySettings

    return PolicySettings(
        preset=args.preset, cells_per_d=args.cells_per_d, t_start=args.t_start,
        t_end=args.t_end, eps_max=args.eps_max, seed=args.seed,
        **({} if args.what == "windows" else dict(
            window=args.window, learning_rate=args.lr, clip_norm=args.clip_norm,
            episodes=args.episodes)),
    )


def run_policy_cli(args) -> dict:
    from experiments.gradient_policy import run_policy

    settings = _policy_settings(args)
    run_dir = args.run_dir or pathlib.Path("runs") / (
        f"gradient-policy-{settings.task().flow.name}-k{settings.window}")
    summary = run_policy(settings, run_dir, td3_dir=args.td3,
                         ref_path=args.reference, resume=args.resume)
    first = summary["first_episode_at_95"]
    print(f"gradient policy: final Cd {summary['final_cd_late']:.4f} at eps "
          f"({summary['final_eps_late'][0]:+.2f}, {summary['final_eps_late'][1]:+.2f})"
          f", first episode at 95 %: {first}, wall to it "
          f"{summary['wall_s_to_95'] or float('nan'):.0f} s")
    for s in summary.get("td3", {}).get("per_seed", []):
        print(f"TD3 seed {s['seed']}: first episode at 95 %: "
              f"{s['first_episode_at_95']}, wall to it "
              f"{s['wall_s_to_95'] or float('nan'):.0f} s, final Cd "
              f"{s['final_cd_late']:.4f}")
    print(f"run folder {run_dir}")
    return summary


def run_windows_cli(args) -> list[dict]:
    from experiments.gradient_policy import run_windows

    settings = _policy_settings(args)
    run_dir = args.run_dir or pathlib.Path("runs") / (
        f"gradient-windows-{settings.task().flow.name}")
    rows = run_windows(settings, run_dir, sorted(set(args.windows)),
                       starts=args.starts, spacing=args.spacing)
    print(f"run folder {run_dir}")
    return rows


def main(argv=None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.what != "static":
        if args.what == "policy" and not (args.window >= 1 and args.episodes >= 1
                                          and args.lr > 0):
            parser.error("--window and --episodes must be >= 1 and --lr > 0")
        if args.what == "windows" and not (min(args.windows) >= 1
                                           and args.starts >= 1 and args.spacing >= 1):
            parser.error("--windows, --starts and --spacing must be >= 1")
        try:
            (run_policy_cli if args.what == "policy" else run_windows_cli)(args)
        except ValueError as e:
            parser.error(str(e))
        return 0
    if args.iterations < 1 or args.inner < 1 or not args.lr > 0:
        parser.error("--iterations and --inner must be >= 1 and --lr > 0")
    if not (args.t_settle >= 0 and args.t_average > 0 and args.eps_max > 0):
        parser.error("--t-settle must be >= 0, --t-average and --eps-max > 0")
    if any(abs(x) > args.eps_max for x in args.start):
        parser.error(f"--start must lie in [-{args.eps_max}, {args.eps_max}]^2")
    try:
        run_static(args)
    except ValueError as e:  # a --reference without a sweep of this flow
        parser.error(str(e))
    return 0


if __name__ == "__main__":
    sys.exit(main())
