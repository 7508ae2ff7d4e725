"""The paper's tank experiments in one go: cases I, II, III and the power task.

    python -m jaxflow.envs.tank_emulator --port 8101 --lockstep --speedup 10 \\
        --reset-s 40 --noise-std 1.0 &
    python -m experiments.tank_study --tank http://127.0.0.1:8101/ --seeds 5 \\
        --episodes 12 --out runs/tank-study

Fan et al. (arXiv 2003.03419), Sec. 4 and Figs. 3-4: in the tank, case I (reward
-sgn(Cd) Cd^2 - 0.1 Cl^2 on Kalman-filtered forces) reached the best static drag Cd*
in about 10 episodes, case II (no filter) did worse, case III (no lift term) was
slower; the learned power-gain efficiency eta reached the best static one. Each task
is a run folder of ``experiments.tank_drag_reduction`` under ``--out`` (resumed if
it is there), one after another against the same tank; then one figure of the three
cases' learning curves and a table (printed, and in ``study.json``): per task the
late-window Cd (or eta) of the first and last episodes, mean +- std over seeds, and
per seed the first episode reaching 95 % of the best static drag reduction.
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import sys

import numpy as np

TASKS = (("I", "drag"), ("II", "drag"), ("III", "drag"), ("I", "power"))


def folder(out: pathlib.Path, case: str, task: str) -> pathlib.Path:
    return out / ("power" if task == "power" else f"case-{case}")


def table(out: pathlib.Path) -> list[dict]:
    from experiments.flow_control import read_metrics

    rows = []
    for case, task in TASKS:
        run = folder(out, case, task)
        summary = json.loads((run / "summary.json").read_text())
        metrics = read_metrics(run / "metrics.csv")
        n_ep = max(r["episode"] for r in metrics)
        n_seeds = max(r["seed"] for r in metrics) + 1
        key = "reward_late_mean" if task == "power" else "cd_late_mean"
        x = np.full((n_ep, n_seeds), np.nan)
        for r in metrics:
            x[r["episode"] - 1, r["seed"]] = r[key]
        ref = summary.get("reference", {})
        rows.append(
            {
                "task": "power" if task == "power" else f"case {case}",
                "quantity": "eta" if task == "power" else "Cd",
                "first_mean": float(np.mean(x[0])),
                "first_std": float(np.std(x[0])),
                "last_mean": float(np.mean(x[-1])),
                "last_std": float(np.std(x[-1])),
                "first_episode_reaching_95": ref.get("first_episode_reaching_95"),
                "static_eta_max": (summary.get("static_eta_max") or {}).get("eta"),
                "eps_last_mean": [
                    float(np.mean(summary["eps1_late_mean"][-1])),
                    float(np.mean(summary["eps2_late_mean"][-1])),
                ],
                "episodes": n_ep,
                "seeds": n_seeds,
            }
        )
    return rows


def main(argv=None) -> int:
    from experiments import tank_drag_reduction as single
    from experiments.flow_control import SettingsError
    from experiments.flow_control_plots import compare_runs
    from experiments.tank_control import reference, run, settings_from_run

    p = argparse.ArgumentParser(
        prog="python -m experiments.tank_study",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--tank", required=True)
    p.add_argument("--token", default=None)
    p.add_argument("--episodes", type=int, default=12)
    p.add_argument("--seeds", type=int, default=5)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--updates", type=int, default=1000)
    p.add_argument("--hidden", type=int, nargs="+", default=[256, 256])
    p.add_argument("--batch", type=int, default=512)
    p.add_argument("--reference", default="surrogate")
    p.add_argument("--out", type=pathlib.Path, default=pathlib.Path("runs/tank-study"))
    p.add_argument("--no-progress", action="store_true")
    args = p.parse_args(argv)
    token = args.token or os.environ.get("JAXFLOW_TOKEN")
    base = single.build_parser().parse_args(
        ["--tank", args.tank, "--episodes", str(args.episodes), "--seeds",
         str(args.seeds), "--seed", str(args.seed), "--updates", str(args.updates),
         "--batch", str(args.batch), "--reference", args.reference, "--hidden",
         *map(str, args.hidden)]
    )
    try:
        for case, task in TASKS:
            ns = argparse.Namespace(**dict(vars(base), case=case, task=task))
            settings = single.settings_from_args(ns)
            run_dir = folder(args.out, case, task)
            resume = (run_dir / "config.json").is_file()
            if resume:
                settings = settings_from_run(run_dir).replace(tank=args.tank)
            print(f"{task} case {case}: {'resuming' if resume else 'starting'} "
                  f"{run_dir}", flush=True)
            run(settings, run_dir, resume=resume, token=token,
                progress=not args.no_progress)
    except SettingsError as err:
        p.exit(2, f"{p.prog}: error: {err}\n")
    rows = table(args.out)
    facts = json.loads((folder(args.out, "I", "drag") / "config.json").read_text())
    ref = reference(settings_from_run(folder(args.out, "I", "drag")), facts["tank"])
    labels = {
        "I": "case I: drag-lift reward, Kalman filter",
        "II": "case II: drag-lift reward, no filter",
        "III": "case III: drag reward, Kalman filter",
    }
    fig = compare_runs(
        [folder(args.out, c, "drag") for c in ("I", "II", "III")],
        [labels[c] for c in ("I", "II", "III")],
        ref,
        args.out / "cases.png",
        title=f"tank, {rows[0]['seeds']} seeds",
        cd_label="Cd (measured, t ≥ still + 5 s)",
    )
    (args.out / "study.json").write_text(json.dumps({"rows": rows}, indent=2))
    print(f"figure {fig}")
    print("| task | quantity, episode 1 | last episode | first episode at 95 %, "
          "per seed | eps1, eps2 (last) |")
    print("|---|---|---|---|---|")
    for r in rows:
        q = r["quantity"]
        extra = (f" (best static {r['static_eta_max']:.3f})"
                 if r["static_eta_max"] is not None and q == "eta" else "")
        first = "—" if q == "eta" else r["first_episode_reaching_95"]
        print(f"| {r['task']} | {q} {r['first_mean']:.3f} ± {r['first_std']:.3f} | "
              f"{r['last_mean']:.3f} ± {r['last_std']:.3f}{extra} | {first} | "
              f"{r['eps_last_mean'][0]:.2f}, {r['eps_last_mean'][1]:.2f} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
