"""Gradient-based control beside RL: the static optimum and a closed-loop policy found
by the solver's gradient.

    python -m experiments.gradient_control static --preset paper
    python -m experiments.gradient_control windows --windows 1,4,16,64 --starts 3
    python -m experiments.gradient_control policy --window 16 --td3 runs/drag-paper-s1
    python -m experiments.gradient_control policy --resume runs/gradient-policy-...

Each subcommand writes a run folder of its own (the one run protocol,
``agents.runfolder``): ``--run-dir DIR`` a new (absent or empty) folder,
``--resume DIR`` continues it (options typed beside it must equal the stored
ones; a finished run only has its summary and figure rewritten), ``--json PATH``
the summary as JSON. Every subcommand takes the flow options (``--preset``,
``--cells-per-d``, ``--re``, ``--domain LxH``, ``--immersion``, ``--dt``; without
``--dt``: 0.0075 D/U at 24 cells per D, elsewhere from the stability limit, a whole
number of steps per 0.12 D/U control interval). Inputs are checked before anything
is computed: the flow and the windows, ``--reference`` (a sweep of the same flow),
``--td3`` (a run folder of ``experiments.drag_reduction`` with its summary), the
wake cache.

``static``: Fan et al. (arXiv 2003.03419), Fig. 2 find the best constant rotation by a
13 x 13 sweep of constant-rotation runs. Here the same objective, the main cylinder's
mean Cd over ``--t-average`` D/U after ``--t-settle`` D/U from the developed wake at
``--t-start`` (the static sweep's measurement), is descended by projected Adam on
(eps1, eps2) in the box from (``--eps1``, ``--eps2``), with the gradient by reverse
mode through the checkpointed rollout (``jaxflow.control``). The run folder holds
``config.json`` (the manifest), ``metrics.csv`` (per iteration: eps, Cd, gradient,
wall time; a resume replays it exactly and goes on), ``summary.json`` (the point, its
Cd, the cost in solver-step equivalents against the sweep's) and
``gradient_static.png`` (the objective and eps per iteration, and the path drawn on
the static Cd map when a sweep of the same flow exists: ``runs/sweep-<preset>`` or
``--reference``). The cost of an iteration in solver-step equivalents is measured, not
assumed: the wall time of one value-and-gradient evaluation over that of the forward
rollout alone, times the rollout's steps.

``policy``: TD3's actor (2 x 256, tanh) trained on the main job's task by truncated
backpropagation through the environment over windows of ``--window`` actions
(``agents.bptt``), a gradient step after every window; the run folder
(``experiments.gradient_policy``) holds ``config.json``, ``windows.csv``,
``metrics.csv``, ``traces/``, a checkpoint after every episode, ``summary.json``
(episodes and wall time to 95 % of the static reduction, against ``--td3 RUN_DIR``) and
``gradient_policy.png``.

``windows``: the norm of the window objective's gradient and the agreement between
gradients from different start states, against the window length (``--windows``, a
comma list); ``windows_study.csv`` and ``gradients.npz`` after every length.
"""

from __future__ import annotations

import json
import pathlib
import sys
import time

import numpy as np

from agents import runfolder
from agents.settings import require
from experiments import cli
from experiments.gradient_policy import (
    COMMANDS,
    PolicySettings,
    StaticSettings,
    WindowsSettings,
    check_flow_match,
    check_run_dir_arg,
    check_stored,
    check_td3,
    open_run,
    policy_extra,
    reference,
    study_windows,
    sweep_summary,
    train_policy,
    windows_extra,
)
from jaxflow import files, paper
from jaxflow.envs.cylinders import PRESETS

PROG = "python -m experiments.gradient_control"
HELP = {
    "static": "the static optimum by gradient",
    "policy": "the closed-loop policy by truncated BPTT",
    "windows": "the gradient norm against the window length",
}


#: A finite number > 0 (the step sizes, the clip norm).
_positive_float = cli.number(0, low_open=True)


def _add_common(q, *, t_end: bool) -> None:
    cli.add_flow_arguments(q, presets=PRESETS)
    g = q.add_argument_group("task")
    g.add_argument("--t-start", type=float, default=paper.T_START,
                   help="where control starts (D/U): the developed wake's time")
    if t_end:
        g.add_argument("--t-end", type=float, default=paper.T_END,
                       help="where each episode ends (D/U)")
    g.add_argument("--eps-max", type=float, default=paper.EPS_MAX,
                   help="largest rotation rate |eps| (<= the flow's 5)")


def _add_static(q) -> None:
    _add_common(q, t_end=False)
    g = q.add_argument_group("descent")
    g.add_argument("--t-settle", type=float, default=paper.T_SETTLE,
                   help="D/U after --t-start before averaging")
    g.add_argument("--t-average", type=float, default=10.0,
                   help="length of the averaging window (D/U)")
    g.add_argument("--eps1", type=float, default=0.0,
                   help="where the descent starts: eps1 (default 0)")
    g.add_argument("--eps2", type=float, default=0.0,
                   help="where the descent starts: eps2 (default 0)")
    g.add_argument("--iterations", type=cli.positive_int, default=15,
                   help="Adam iterations at most (one value and gradient each)")
    g.add_argument("--lr", type=_positive_float, default=1.0, help="Adam step on eps")
    g.add_argument("--inner", type=cli.positive_int, default=16,
                   help="solver steps per checkpoint of the reverse pass")
    g.add_argument("--reference", type=cli.path, default=None, metavar="SWEEP_DIR",
                   help="a static sweep of the same flow (default runs/sweep-<preset> "
                   "if there is one)")
    cli.add_run_arguments(q, run_dir_default="runs/gradient-static-<preset>-<time>")


def _add_policy(q) -> None:
    _add_common(q, t_end=True)
    g = q.add_argument_group("learning")
    g.add_argument("--seed", type=int, default=0,
                   help="the actor's initial weights (default 0)")
    g.add_argument("--window", type=cli.positive_int, default=16,
                   help="actions per gradient (k)")
    g.add_argument("--episodes", type=cli.positive_int, default=6,
                   help="episodes from the developed wake")
    g.add_argument("--lr", type=_positive_float, default=1e-3,
                   help="Adam step on the actor")
    g.add_argument("--clip-norm", type=_positive_float, default=None,
                   help="clip each window's gradient to this global norm")
    g.add_argument("--td3", type=cli.path, default=None, metavar="RUN_DIR",
                   help="a run folder of experiments.drag_reduction to compare with")
    g.add_argument("--reference", type=cli.path, default=None, metavar="SWEEP_DIR",
                   help="a static sweep of the same flow (default runs/sweep-<preset> "
                   "if there is one)")
    cli.add_run_arguments(
        q, run_dir_default="runs/gradient-policy-<preset>-k<window>-<time>")


def _add_windows(q) -> None:
    _add_common(q, t_end=True)
    g = q.add_argument_group("study")
    g.add_argument("--seed", type=int, default=0,
                   help="the initial actor's weights (default 0)")
    g.add_argument("--windows", type=cli.int_list,
                   default=(1, 2, 4, 8, 16, 32, 64, 128), metavar="K[,K...]",
                   help="window lengths in actions, a comma list")
    g.add_argument("--starts", type=cli.positive_int, default=5,
                   help="start states along the initial policy's trajectory")
    g.add_argument("--spacing", type=cli.positive_int, default=40,
                   help="actions between start states")
    cli.add_run_arguments(q, run_dir_default="runs/gradient-windows-<preset>-<time>")


ADD = {"static": _add_static, "policy": _add_policy, "windows": _add_windows}


def build_parser():
    """The command with its three subcommands (``--help`` of each shows its options
    and defaults)."""
    p = cli.make_parser(PROG, __doc__)
    sub = p.add_subparsers(dest="what", required=True,
                           metavar="{static,policy,windows}")
    for what, text in HELP.items():
        ADD[what](sub.add_parser(what, help=text, description=f"{text}.",
                                 formatter_class=cli.HelpFormatter))
    return p


def sub_parser(what: str):
    """One subcommand's parser on its own (the one ``cli.prepare`` reads)."""
    q = cli.make_parser(f"{PROG} {what}", f"{HELP[what]}; see {PROG} --help.")
    ADD[what](q)
    return q


# -- settings --------------------------------------------------------------------------


def build_settings(what: str, args):
    """The subcommand's settings from its options (one :class:`SettingsError` line)."""
    flow = dict(preset=args.preset, cells_per_d=args.cells_per_d, re=args.re,
                domain=args.domain, immersion=args.immersion, dt=args.dt,
                t_start=args.t_start, eps_max=args.eps_max)
    if what == "static":
        return StaticSettings(
            **flow, t_settle=args.t_settle, t_average=args.t_average, eps1=args.eps1,
            eps2=args.eps2, iterations=args.iterations, learning_rate=args.lr,
            inner=args.inner)
    if what == "policy":
        return PolicySettings(
            **flow, t_end=args.t_end, window=args.window, learning_rate=args.lr,
            clip_norm=args.clip_norm, episodes=args.episodes, seed=args.seed)
    return WindowsSettings(
        **flow, t_end=args.t_end, seed=args.seed, windows=tuple(args.windows),
        starts=args.starts, spacing=args.spacing)


def options_for(what: str, settings, **extra) -> dict:
    """The options of ``what`` that build ``settings`` (a run made from Python records
    them, so ``--resume`` on the command line continues it)."""
    options = vars(sub_parser(what).parse_args([]))
    fields = settings.to_dict()
    for dest in options:
        if dest in fields:
            options[dest] = fields[dest]
    if "learning_rate" in fields:
        options["lr"] = fields["learning_rate"]
    options.update(extra)
    return runfolder.json_value(options)


# -- static ---------------------------------------------------------------------------


def _sweep(flow, path=None) -> tuple[dict, list[dict]] | None:
    """The static sweep of the same flow (``flow_reference.sweep_reference``): its
    summary with its window (``t_settle``, ``t_average``), and its table; a bad one
    is one :class:`RunError` line, before any computing."""
    from experiments.validation.sweep_table import read_table

    summary = sweep_summary(flow, path)
    if summary is None:
        return None
    folder = pathlib.Path(summary["folder"])
    name = path or folder
    config = runfolder.read_json(folder / "config.json",
        what=f"--reference {name}: config")
    window = {}
    for key in ("t_settle", "t_average"):
        for where in (summary, config, config.get("settings") or {},
                      config.get("options") or {}):
            if isinstance(where.get(key), int | float):
                window[key] = float(where[key])
                break
        else:
            raise runfolder.RunError(f"--reference {name}: the sweep records no {key}")
    try:
        rows = read_table(folder / "table.csv")
        missing = sorted({c for r in rows for c in ("eps1", "eps2", "cd_mean")
                          if c not in r})
        if missing:
            raise KeyError(", ".join(missing))
    except (OSError, ValueError, KeyError, TypeError) as err:
        raise runfolder.RunError(f"--reference {name}: {folder / 'table.csv'} is "
                            f"unreadable ({type(err).__name__})") from None
    if not rows:
        raise runfolder.RunError(f"--reference {name}: {folder / 'table.csv'} holds no "
                            "points")
    return {**config, **summary, **window}, rows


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
        if min(cd.shape) > 1:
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


STATIC_COLUMNS = ("iteration", "eps1", "eps2", "cd", "grad1", "grad2", "wall_s")


def _read_static_rows(path) -> list[dict]:
    from experiments.flowrl.records import read_metrics

    rows = [{k: int(v) if k == "iteration" else float(v) for k, v in r.items()}
            for r in read_metrics(path)]
    if not rows or any(set(r) != set(STATIC_COLUMNS) for r in rows):
        raise ValueError("no rows" if not rows else "not the static descent's columns")
    if [r["iteration"] for r in rows] != list(range(1, len(rows) + 1)):
        raise ValueError("the iterations are not 1, 2, ...")
    return rows


def static_extra(settings: StaticSettings) -> dict:
    flow = settings.flow()
    n_settle, n_average = settings.steps()
    return {"flow": flow.to_dict(), "n_settle": n_settle, "n_average": n_average,
            "rollout_steps": settings.inner * -(-(n_settle + n_average)
                                                // settings.inner)}


def run_static(settings: StaticSettings, run_dir, *, reference=None,
               progress: bool = True, resume: bool = False) -> dict:
    """The static optimum by projected Adam into ``run_dir`` (Python API of
    ``static``); ``resume=True`` replays the folder's iterations and goes on (a
    finished run: the summary and figure are rewritten). Returns the summary."""
    from jaxflow.wake import check_cache_dir

    require(settings, StaticSettings, "run_static(): settings")
    run_dir = check_run_dir_arg(run_dir, "run_static()")
    sweep = _sweep(settings.flow(), reference)
    check_cache_dir()
    run, finished = open_run(
        run_dir, "static", settings, resume=resume,
        options=options_for("static", settings, reference=reference),
        total=settings.iterations, unit="iterations", extra=static_extra(settings))
    with run:
        return descend(run, settings, finished=finished, sweep=sweep,
                       progress=progress)


def descend(run: runfolder.Run, settings: StaticSettings, *, finished: bool, sweep,
            progress: bool = True) -> dict:
    """The computing of :func:`run_static` in an opened run folder."""
    from experiments.flowrl.records import write_rows

    flow = settings.flow()
    run_dir = run.path
    n_settle, n_average = settings.steps()
    n_steps = settings.inner * -(-(n_settle + n_average) // settings.inner)
    stored = []
    if finished or run.done > 0:
        stored = run.require("metrics.csv", reader=_read_static_rows)
    records = list(stored)
    t_forward = run.manifest.get("forward_wall_s")
    if finished:
        print(f"{run_dir}: the run is finished ({len(records)} iterations); its "
              "summary and figure are rewritten from its table", flush=True)
    else:
        records, t_forward = _descend(run, settings, flow, stored, n_settle,
                                      n_average, n_steps, t_forward, progress)
        write_rows(run_dir / "metrics.csv", records)
    # Iteration 1 compiles; the steady cost is the median of the others.
    walls = [r["wall_s"] for r in records]
    steady = float(np.median(walls[1:] or walls[:1]))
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
        "settings": settings.to_dict(),
        "run_dir": str(run_dir),
    }
    if sweep is not None:
        ref, rows = sweep
        steps_per_point = int(round(ref["t_settle"] / flow.dt)) + int(
            round(ref["t_average"] / flow.dt))
        summary["sweep"] = {
            "folder": ref["folder"],
            "best": ref["best"],
            "points": len(rows),
            "solver_steps": len(rows) * steps_per_point,
            "points_169_solver_steps": 169 * steps_per_point,
        }
    files.atomic_write(run_dir / "summary.json",
                           json.dumps(summary, indent=2))
    fig = _figure(run_dir / "gradient_static.png", records, sweep, settings.eps_max,
                  f"static optimum by gradient, {flow.name}")
    summary["figure"] = str(fig)
    run.finish()
    return summary


def _descend(run, settings, flow, stored, n_settle, n_average, n_steps, t_forward,
             progress):
    import jax
    import jax.numpy as jnp

    from experiments.flowrl.records import write_rows
    from jaxflow.control import mean_drag_objective, optimise_static
    from jaxflow.solver import make_rollout
    from jaxflow.wake import developed_wake

    wake = developed_wake(flow, settings.t_start, progress=progress)
    value_and_grad = mean_drag_objective(flow, wake, n_settle, n_average,
                                         inner=settings.inner)
    if t_forward is None:
        # The cost of one iteration in forward solver steps, measured once per run.
        forward = jax.jit(make_rollout(flow, n_steps))
        rotation = jnp.zeros(3, wake.u.dtype)
        jax.block_until_ready(forward(wake, rotation))
        t0 = time.perf_counter()
        jax.block_until_ready(forward(wake, rotation))
        t_forward = time.perf_counter() - t0
        run.update(forward_wall_s=t_forward)
    records = []

    def objective(eps):
        i = len(records)
        if i < len(stored):  # a resume replays the stored iterations exactly
            r = stored[i]
            if np.max(np.abs(np.asarray(eps, np.float64) - [r["eps1"], r["eps2"]])) \
                    > 1e-6:
                raise runfolder.RunError(
                    f"--resume {run.path}: iteration {i + 1} of metrics.csv is at eps "
                    f"({r['eps1']:g}, {r['eps2']:g}) but the replayed descent reaches "
                    f"{np.asarray(eps).tolist()}; start a new run")
            return r["cd"], np.array([r["grad1"], r["grad2"]])
        return value_and_grad(eps)

    def on_step(step):
        if step.iteration <= len(stored):
            records.append(stored[step.iteration - 1])
            return
        records.append({
            "iteration": step.iteration,
            "eps1": float(step.eps[0]),
            "eps2": float(step.eps[1]),
            "cd": step.cd,
            "grad1": float(step.grad[0]),
            "grad2": float(step.grad[1]),
            "wall_s": step.wall_s,
        })
        write_rows(run.path / "metrics.csv", records)
        run.progress(len(records), files=["metrics.csv"])
        print(
            f"iteration {step.iteration}: eps ({step.eps[0]:+.3f}, "
            f"{step.eps[1]:+.3f}), Cd {step.cd:.4f}, grad ({step.grad[0]:+.3f}, "
            f"{step.grad[1]:+.3f}), {step.wall_s:.1f} s",
            flush=True,
        )

    if stored:
        print(f"resuming after iteration {len(stored)} of {settings.iterations}",
              flush=True)
    optimise_static(
        objective,
        settings.eps_max,
        start=(settings.eps1, settings.eps2),
        iterations=settings.iterations,
        learning_rate=settings.learning_rate,
        on_step=on_step,
    )
    return records, t_forward


def _print_static(summary: dict) -> None:
    n = summary["forward_steps_per_iteration"]
    print(f"best point eps = ({summary['point'][0]:+.3f}, {summary['point'][1]:+.3f}),"
          f" Cd {summary['cd']:.4f}, after {summary['iterations']} iterations")
    print(f"cost: {summary['solver_step_equivalents']:.0f} solver-step equivalents "
          f"({summary['gradient_over_forward_time']:.2f} x a forward rollout of "
          f"{n} steps per iteration)")
    if "sweep" in summary:
        s = summary["sweep"]
        print(f"sweep: best eps ({s['best']['eps1']:+.2f}, {s['best']['eps2']:+.2f}), "
              f"Cd {s['best']['cd']:.4f}, {s['points']} points = {s['solver_steps']} "
              f"solver steps (169 points: {s['points_169_solver_steps']})")
    print(f"run folder {summary['run_dir']}, figure {summary['figure']}")


def _print_policy(summary: dict) -> None:
    first = summary["first_episode_at_95"]
    wall = summary["wall_s_to_95"]
    print(f"gradient policy: final Cd {summary['final_cd_late']:.4f} at eps "
          f"({summary['final_eps_late'][0]:+.2f}, {summary['final_eps_late'][1]:+.2f})"
          f", first episode at 95 %: {first}, wall to it "
          f"{'-' if wall is None else f'{wall:.0f} s'}")
    for s in summary.get("td3", {}).get("per_seed", []):
        wall = s["wall_s_to_95"]
        print(f"TD3 seed {s['seed']}: first episode at 95 %: "
              f"{s['first_episode_at_95']}, wall to it "
              f"{'-' if wall is None else f'{wall:.0f} s'}, final Cd "
              f"{s['final_cd_late']:.4f}")
    print(f"run folder {summary['run_dir']}")


# -- the command line ------------------------------------------------------------------


def _print_windows(rows: list[dict]) -> None:
    """The study's table (``windows_study.csv``), as RESULTS.md quotes it."""
    print("| k (actions) | window (D/U) | gradient norm, median [min, max] | mean "
          "cosine between starts | mean cosine to the longest window, same start | "
          "s per gradient |")
    print("|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['window']} | {r['window_t']:.3g} | {r['norm_median']:.3g} "
              f"[{r['norm_min']:.3g}, {r['norm_max']:.3g}] | {r['cosine_mean']:.2f} | "
              f"{r['cosine_to_longest']:.2f} | {r['wall_s']:.3g} |")


def _default_dir(what):
    def name(args, s):
        tail = f"-k{s.window}" if what == "policy" else ""
        return cli.default_run_dir(f"gradient-{what}-{s.preset}{tail}")

    return name


def _take_over(what: str, prep, *, total: int, unit: str, extra: dict):
    """The last checks of a resume (the flow, the stored files), then the run."""
    finished = bool(prep.resumed and prep.run.finished)
    if prep.resumed:
        check_flow_match(prep.run, prep.settings.flow())
        check_stored(what, prep.run)
    return prep.start(total=total, unit=unit, extra=extra), finished


def main(argv=None) -> int:
    from jaxflow.wake import check_cache_dir

    argv = list(sys.argv[1:] if argv is None else argv)
    args = build_parser().parse_args(argv)  # --help, a missing or bad subcommand
    what = args.what
    parser = sub_parser(what)
    with cli.errors(parser):
        prep = cli.prepare(parser, argv[argv.index(what) + 1:], COMMANDS[what],
                           build=lambda a: build_settings(what, a),
                           default_dir=_default_dir(what))
        s, args = prep.settings, prep.args
        progress = not args.no_progress
        if what == "static":
            sweep = _sweep(s.flow(), args.reference)
            check_cache_dir()
            run, finished = _take_over(what, prep, total=s.iterations,
                                       unit="iterations", extra=static_extra(s))
            with run:
                summary = descend(run, s, finished=finished, sweep=sweep,
                                  progress=progress)
            _print_static(summary)
        elif what == "policy":
            td3 = None if args.td3 is None else check_td3(args.td3)
            ref = reference(s.flow(), args.reference)
            check_cache_dir()
            run, finished = _take_over(what, prep, total=s.episodes, unit="episodes",
                                       extra=policy_extra(s, ref, td3))
            with run:
                summary = train_policy(run, s, finished=finished, td3=td3, ref=ref,
                                       progress=progress)
            _print_policy(summary)
        else:
            check_cache_dir()
            run, finished = _take_over(what, prep, total=len(s.windows),
                                       unit="windows", extra=windows_extra(s))
            with run:
                rows = study_windows(run, s, finished=finished, progress=progress)
            summary = {"settings": s.to_dict(), "rows": rows, "run_dir": str(run.path)}
            _print_windows(rows)
            print(f"run folder {run.path}")
        runfolder.write_output_json(args.json, summary)
    return 0


if __name__ == "__main__":
    sys.exit(main())
