"""The Kalman-filter ablation in simulation: cases I, II and III under sensor noise.

    python -m experiments.kalman_ablation --sensor-noise 2.0 --seeds 5 \\
        --out runs/ablation

Fan et al. (arXiv 2003.03419), Sec. 3.1: in the tank, case I (reward -sgn(Cd) Cd^2 -
0.1 Cl^2, Kalman-filtered forces) reached the best static drag fastest, case II (the
same reward, no filter) did worse, case III (-sgn(Cd) Cd^2, filtered) was slower. Here
the three cases run on the simulated flow with Gaussian noise of std ``--sensor-noise``
added to the observed (Cd, Cl), each as a run folder of the main job
(``experiments.drag_reduction --case C``) under ``--out/case-C``, one after the other
(each resumes if it is already there). Then one figure of the three learning curves
(mean +-1 std over seeds of the true Cd and Cl over t >= t_start + 5) and a table.
The options not listed here are the main job's (``--t-end``, ``--projections``, ...).
"""

from __future__ import annotations

import argparse
import json
import pathlib
import sys

import numpy as np

from experiments import drag_reduction

CASE_ORDER = ("I", "II", "III")


def build_parser():
    p = argparse.ArgumentParser(
        prog="python -m experiments.kalman_ablation",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    drag_reduction.add_common_arguments(p)
    p.add_argument("--explore-std", type=float, default=0.1)
    p.add_argument("--out", type=pathlib.Path, default=pathlib.Path("runs/ablation"))
    p.set_defaults(seeds=5, sensor_noise=2.0)
    return p


def table(out: pathlib.Path, target: float | None) -> list[dict]:
    """Per case: mean +- std over seeds of Cd in the first and last episodes, and the
    first episode whose Cd reaches ``target`` per seed."""
    from experiments.flow_control import read_metrics

    rows = []
    for case in CASE_ORDER:
        metrics = read_metrics(out / f"case-{case}" / "metrics.csv")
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


def main(argv=None) -> int:
    from experiments.flow_control import SettingsError, find_reference, run
    from experiments.flow_control_plots import compare_runs

    parser = build_parser()
    args = parser.parse_args(argv)
    cases = {}
    try:
        drag_reduction.check_args(args)
        for case in CASE_ORDER:
            ns = argparse.Namespace(**vars(args), case=case, reward=None, filter=None)
            cases[case] = drag_reduction.settings_from_args(ns)
            cases[case].task()  # validates the flow before anything is computed
        ref = find_reference(cases["I"], args.reference)
    except SettingsError as err:
        parser.exit(2, f"{parser.prog}: error: {err}\n")
    if args.distributed:
        import jax

        jax.distributed.initialize()
    for case, settings in cases.items():
        run_dir = args.out / f"case-{case}"
        resume = (run_dir / "config.json").is_file()
        print(f"case {case}: {'resuming' if resume else 'starting'} {run_dir}")
        try:
            run(
                settings,
                run_dir,
                resume=resume,
                progress=not args.no_progress,
                reference=args.reference,
            )
        except SettingsError as err:
            parser.exit(2, f"{parser.prog}: error: {err}\n")
    target = None
    if ref is not None:
        target = ref["cd0"] - 0.95 * (ref["cd0"] - ref["best"]["cd"])
    rows = table(args.out, target)
    labels = {
        "I": "case I: drag-lift reward, Kalman filter",
        "II": "case II: drag-lift reward, no filter",
        "III": "case III: drag reward, Kalman filter",
    }
    fig = compare_runs(
        [args.out / f"case-{c}" for c in CASE_ORDER],
        [labels[c] for c in CASE_ORDER],
        ref,
        args.out / "ablation.png",
        title=f"Kalman ablation, sensor noise std {args.sensor_noise:g}, "
        f"{args.seeds} seeds",
    )
    result = {"sensor_noise": args.sensor_noise, "target_cd_95": target, "cases": rows}
    (args.out / "ablation.json").write_text(json.dumps(result, indent=2))
    print(f"figure {fig}")
    print(
        "| case | Cd, episode 1 | Cd, last episode | first episode at 95 %, per seed |"
    )
    print("|---|---|---|---|")
    for r in rows:
        m, s = r["cd_per_episode_mean"], r["cd_per_episode_std"]
        print(
            f"| {r['case']} | {m[0]:.3f} ± {s[0]:.3f} | {m[-1]:.3f} ± {s[-1]:.3f} "
            f"| {r['first_episode_reaching_95']} |"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
