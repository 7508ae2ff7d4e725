"""The static optimum by gradient: the library of ``python -m
experiments.gradient_control static``.

Fan et al. (arXiv 2003.03419), Fig. 2 find the best constant rotation by a 13 x 13
sweep of constant-rotation runs. Here the same objective, the main cylinder's mean Cd
over ``t_average`` D/U after ``t_settle`` D/U from the developed wake at ``t_start``
(the static sweep's measurement), is descended by projected Adam on (eps1, eps2) in
the box, with the gradient by reverse mode through the checkpointed rollout
(``jaxflow.control``). The cost of an iteration in solver-step equivalents is
measured, not assumed: the wall time of one value-and-gradient evaluation over that
of the forward rollout alone, times the rollout's steps.
"""

from __future__ import annotations

import json
import pathlib
import time

import numpy as np

from agents import runfolder
from agents.settings import require
from experiments.flowrl.records import write_rows
from experiments.flowrl.reference import sweep_reference
from experiments.gradient import figures, options, runs
from experiments.gradient.settings import StaticSettings
from experiments.gradient.sweep import checked_summary, reference_errors
from experiments.validation import sweep_table
from jaxflow import control, files, solver, wake


def read_sweep(flow, path=None) -> tuple[dict, list[dict]] | None:
    """The static sweep of the same flow (``sweep_reference``): its
    summary with its window (``t_settle``, ``t_average``), and its table; a bad one
    is one :class:`RunError` line, before any computing."""
    with reference_errors(flow, path):
        summary = checked_summary(sweep_reference(flow, path))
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
        rows = sweep_table.read_table(folder / "table.csv")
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


def static_extra(settings: StaticSettings) -> dict:
    """What a static run's manifest records beside its settings."""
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
    require(settings, StaticSettings, "run_static(): settings")
    run_dir = runs.check_run_dir_arg(run_dir, "run_static()")
    found = read_sweep(settings.flow(), reference)
    wake.check_cache_dir()
    run, finished = runs.open_run(
        run_dir, "static", settings, resume=resume,
        options=options.options_for("static", settings, reference=reference),
        total=settings.iterations, unit="iterations", extra=static_extra(settings))
    with run:
        return descend(run, settings, finished=finished, sweep=found,
                       progress=progress)


def run_prepared(prep) -> dict:
    """``static`` after ``cli.prepare`` (``prep``): the sweep and the wake cache
    checked, the run folder written or taken over, the descent. Returns the
    summary."""
    s, args = prep.settings, prep.args
    found = read_sweep(s.flow(), args.reference)
    wake.check_cache_dir()
    run, finished = runs.take_over("static", prep, total=s.iterations,
                                   unit="iterations", extra=static_extra(s))
    with run:
        return descend(run, s, finished=finished, sweep=found,
                       progress=not args.no_progress)


def descend(run: runfolder.Run, settings: StaticSettings, *, finished: bool, sweep,
            progress: bool = True) -> dict:
    """The computing of :func:`run_static` in an opened run folder."""
    flow = settings.flow()
    run_dir = run.path
    n_settle, n_average = settings.steps()
    n_steps = settings.inner * -(-(n_settle + n_average) // settings.inner)
    stored = []
    if finished or run.done > 0:
        stored = run.require("metrics.csv", reader=runs.read_static_rows)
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
    fig = figures.static_figure(run_dir / "gradient_static.png", records, sweep,
                                settings.eps_max,
                                f"static optimum by gradient, {flow.name}")
    summary["figure"] = str(fig)
    run.finish()
    return summary


def _descend(run, settings, flow, stored, n_settle, n_average, n_steps, t_forward,
             progress):
    import jax
    import jax.numpy as jnp

    developed = wake.developed_wake(flow, settings.t_start, progress=progress)
    value_and_grad = control.mean_drag_objective(flow, developed, n_settle,
                                                 n_average, inner=settings.inner)
    if t_forward is None:
        # The cost of one iteration in forward solver steps, measured once per run.
        forward = jax.jit(solver.make_rollout(flow, n_steps))
        rotation = jnp.zeros(3, developed.u.dtype)
        jax.block_until_ready(forward(developed, rotation))
        t0 = time.perf_counter()
        jax.block_until_ready(forward(developed, rotation))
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
    control.optimise_static(
        objective,
        settings.eps_max,
        start=(settings.eps1, settings.eps2),
        iterations=settings.iterations,
        learning_rate=settings.learning_rate,
        on_step=on_step,
    )
    return records, t_forward
