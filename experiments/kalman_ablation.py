"""The Kalman-filter ablation in simulation: cases I, II and III under sensor noise.

    python -m experiments.kalman_ablation --sensor-noise 2.0 --seeds 5 \\
        --run-dir runs/ablation
    python -m experiments.kalman_ablation --resume runs/ablation

Fan et al. (arXiv 2003.03419), Sec. 3.1: in the tank, case I (reward -sgn(Cd) Cd^2 -
0.1 Cl^2, Kalman-filtered forces) reached the best static drag fastest, case II (the
same reward, no filter) did worse, case III (-sgn(Cd) Cd^2, filtered) was slower. Here
the three cases run on the simulated flow with Gaussian noise of std ``--sensor-noise``
added to the observed (Cd, Cl), one after the other.

The run folder (one run protocol, ``agents.runfolder``) belongs to this command and
holds one sub-run folder per case, ``case-I``, ``case-II``, ``case-III``: each a full
run of the main job's library (a run folder of ``experiments.drag_reduction
--case C``, its own manifest, checkpoint and figures). ``--resume DIR`` continues the
case that was running and then the others; a finished ablation has its table and
figure rewritten. The static reference (Cd0, Cd*) is the sweep of the same flow
(``--reference``, else ``runs/sweep-<preset>``), or else its two points measured once
for all three cases (``reference_points.json`` in the ablation folder). Then one
figure of the three learning curves (mean +-1 std over seeds of the true Cd and Cl in
the late window), ``ablation.json`` and a table. The options not listed here are the
main job's (``--t-end``, ``--projections``, ...).
"""

from __future__ import annotations

import json
import sys

import numpy as np

from agents import runfolder
from experiments import cli, drag_reduction, flow_reference, flow_settings
from jaxflow import files

COMMAND = "experiments.kalman_ablation"
CASE_ORDER = ("I", "II", "III")
LABELS = {
    "I": "case I: drag-lift reward, Kalman filter",
    "II": "case II: drag-lift reward, no filter",
    "III": "case III: drag reward, Kalman filter",
}


def case_folder(case: str) -> str:
    return f"case-{case}"


def build_parser():
    p = cli.make_parser("python -m experiments.kalman_ablation", __doc__)
    drag_reduction.add_common_arguments(p)
    p.set_defaults(seeds=5, sensor_noise=2.0)
    return p


def settings_from_args(args) -> dict:
    """The three cases' settings (as dicts, the manifest's ``settings``), checked
    with everything checkable before computing."""
    from experiments.flow_settings import Settings
    from jaxflow.envs.cylinders import CASES

    cases = {}
    for case in CASE_ORDER:
        common = drag_reduction.common_settings(args)
        if CASES[case]["filter"] != "kalman":  # --filter-start: the filtered cases'
            common["filter_start"] = "x0"
        s = Settings(**common, case=case)
        cases[case_folder(case)] = s.to_dict()
    drag_reduction.check_before_computing(s, args)
    return cases


def cases_of(stored: dict) -> dict:
    from experiments.flow_settings import Settings

    return {
        c: Settings.from_dict(stored[case_folder(c)], where=case_folder(c))
        for c in CASE_ORDER
    }


def table(out, target: float | None) -> list[dict]:
    """Per case: mean +- std over seeds of Cd in the first and last episodes, and the
    first episode whose Cd reaches ``target`` per seed."""
    from experiments.flow_records import read_metrics

    rows = []
    for case in CASE_ORDER:
        metrics = read_metrics(out / case_folder(case) / "metrics.csv")
        n_ep = max(r["episode"] for r in metrics)
        n_seeds = max(r["seed"] for r in metrics) + 1
        cd = np.full((n_ep, n_seeds), np.nan)
        for r in metrics:
            cd[r["episode"] - 1, r["seed"]] = r["cd_late_mean"]
        first = None
        if target is not None:
            first = [
                int(np.argmax(cd[:, s] <= target)) + 1
                if (cd[:, s] <= target).any()
                else None
                for s in range(n_seeds)
            ]
        rows.append(
            {
                "case": case,
                "cd_per_episode_mean": np.nanmean(cd, axis=1).tolist(),
                "cd_per_episode_std": np.nanstd(cd, axis=1).tolist(),
                "first_episode_reaching_95": first,
            }
        )
    return rows


def _reference(prep, settings, progress: bool) -> dict | None:
    """The sweep of the same flow, or its two points measured once in the ablation
    folder (``reference_points.json``) for all three cases."""

    ref = flow_reference.find_reference(settings, prep.args.reference)
    if ref is None:
        ref = flow_reference.static_points(
            settings,
            prep.path,
            progress=progress,
            source="two static runs (eps 0 and the corner), measured once for the "
            f"three cases in {prep.path}",
        )
    return ref


def main(argv=None) -> int:
    from experiments import flow_control
    from jaxflow.wake import check_cache_dir

    parser = build_parser()
    with cli.errors(parser):
        prep = cli.prepare(
            parser,
            argv,
            COMMAND,
            build=settings_from_args,
            default_dir=lambda a, s: cli.default_run_dir("ablation"),
            free=drag_reduction.FREE,
        )
        args = prep.args
        cases = cases_of(prep.settings)
        check_cache_dir()
        subs = {c: prep.path / case_folder(c) for c in CASE_ORDER}
        if prep.resumed:  # each case's own folder, checked before computing
            for c, folder in subs.items():
                if (folder / runfolder.MANIFEST).is_file():
                    sub = runfolder.open_resume(folder, flow_settings.DRAG_COMMAND)
                    runfolder.check_settings_match(sub, cases[c].to_dict())
                    flow_control.check_stored(sub, cases[c])
        # known before any process writes (a case folder another process has just
        # begun must not read as one to resume)
        resumes = {
            c: (folder / runfolder.MANIFEST).is_file() for c, folder in subs.items()
        }
        progress = not args.no_progress
        run = prep.start(
            total=len(CASE_ORDER),
            unit="cases",
            extra={
                **flow_settings.manifest_extra(cases["I"]),
                "cases": {c: case_folder(c) for c in CASE_ORDER},
            },
        )
        with run:
            ref = _reference(prep, cases["I"], progress)
            needed = [
                n for n in [flow_reference.REFERENCE_POINTS] if run.file(n).is_file()
            ]
            for k, case in enumerate(CASE_ORDER):
                folder = subs[case]
                resume = resumes[case]
                print(
                    f"case {case}: {'resuming' if resume else 'starting'} {folder}",
                    flush=True,
                )
                done = flow_control.run(
                    cases[case],
                    folder,
                    resume=resume,
                    progress=progress,
                    reference=ref if ref is not None else False,
                    stop_after=args.stop_after,
                )["episodes_done"]
                if done < cases[case].episodes:  # stopped early (stop_after)
                    print(
                        f"stopped in case {case}; continue with: {parser.prog} "
                        f"--resume {prep.path}"
                    )
                    return 0
                needed.append(f"{case_folder(case)}/{runfolder.MANIFEST}")
                needed.append(f"{case_folder(case)}/metrics.csv")
                run.progress(k + 1, files=needed)
            result = report(run, args, cases, ref)
            run.finish()
        runfolder.write_output_json(args.json, result)
    if runfolder.writes_here():  # several processes: the first one reports
        print_table(result)
    return 0


def report(run: runfolder.Run, args, cases: dict, ref) -> dict | None:
    """The ablation's table (``ablation.json``) and figure (``ablation.png``); None
    in a process other than the first of several (it writes nothing)."""
    from experiments.flow_control_plots import compare_runs

    target = None
    if ref is not None:
        target = ref["cd0"] - 0.95 * (ref["cd0"] - ref["best"]["cd"])
    if not runfolder.writes_here():  # several processes: the first one reads and writes
        return None
    rows = table(run.path, target)
    s = cases["I"]
    fig = compare_runs(
        [run.path / case_folder(c) for c in CASE_ORDER],
        [LABELS[c] for c in CASE_ORDER],
        ref,
        run.path / "ablation.png",
        title=f"Kalman ablation, sensor noise std {s.sensor_noise:g}, {s.seeds} seeds",
        cd_label=f"Cd (true, t ≥ {s.t_late:g})",
    )
    result = {
        "sensor_noise": s.sensor_noise,
        "seeds": s.seeds,
        "episodes": s.episodes,
        "reference": None
        if ref is None
        else {
            "source": ref.get("source"),
            "cd0": float(ref["cd0"]),
            "cd_star": float(ref["best"]["cd"]),
        },
        "target_cd_95": target,
        "cases": rows,
        "run_dir": str(run.path),
        "figure": str(fig),
    }
    files.atomic_write(run.path / "ablation.json", json.dumps(result, indent=2))
    return result


def print_table(result: dict) -> None:
    print(f"figure {result['figure']}")
    print(
        "| case | Cd, episode 1 | Cd, last episode | first episode at 95 %, per seed |"
    )
    print("|---|---|---|---|")
    for r in result["cases"]:
        m, s = r["cd_per_episode_mean"], r["cd_per_episode_std"]
        print(
            f"| {r['case']} | {m[0]:.3f} ± {s[0]:.3f} | {m[-1]:.3f} ± {s[-1]:.3f} "
            f"| {r['first_episode_reaching_95']} |"
        )
    print(f"run folder {result['run_dir']}")


if __name__ == "__main__":
    sys.exit(main())
