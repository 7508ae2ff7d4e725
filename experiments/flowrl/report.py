"""What the flow-RL commands print: a run's summary, its files, the ablation table."""

from __future__ import annotations

import pathlib

import numpy as np


def drag_summary(results: dict) -> None:
    """What ``experiments.drag_reduction`` prints of its results."""
    per_seed = ", ".join(f"{x:.3f}" for x in results["final_cd_late_per_seed"])
    print(
        f"{results['episodes_done']} episodes; last episode's mean Cd over "
        f"t >= {results['t_late']:g} (the late window), per seed: [{per_seed}]"
    )
    evaluated = results.get("final_eval_cd_late_per_seed")
    if evaluated:
        print(
            "deterministic policy, last evaluation's late-window Cd per seed: ["
            + ", ".join(f"{x:.3f}" for x in evaluated)
            + "]"
        )
    print(
        f"wall time of the episodes {results['wall_s_episodes']:.0f} s "
        f"({results['wall_s_episodes'] / 60:.1f} min; this invocation "
        f"{results['wall_s_this_invocation']:.0f} s)"
    )
    ref = results.get("reference")
    if ref:

        def at(first):
            return ", ".join(
                f"seed {s}: " + ("not reached" if f is None else f"episode {f}")
                for s, f in enumerate(first)
            )

        print(
            f"static reference ({ref.get('source')}): Cd0 {ref['cd0']:.3f}, "
            f"Cd* {ref['cd_star']:.3f}; 95 % of the best reduction means "
            f"Cd <= {ref['target_cd_95']:.3f}: "
            f"{at(ref['first_episode_reaching_95']) or 'no episode yet'}"
        )
        if "first_eval_episode_reaching_95" in ref:
            print(
                "  deterministic evaluation: "
                f"{at(ref['first_eval_episode_reaching_95']) or 'no episode yet'}"
            )
    print_files(results)


def print_files(results: dict) -> None:
    """The run folder, its figures and its summary.json (the last lines printed)."""
    run_dir = pathlib.Path(results["run_dir"])

    def short(p):
        p = pathlib.Path(p)
        return p.name if p.parent == run_dir else str(p)

    figures = results.get("figures") or []
    print(f"run folder {run_dir}")
    if figures:
        print(f"figures: {', '.join(short(p) for p in figures)}")
    print(f"summary: {results.get('summary_json', run_dir / 'summary.json')}")


def power_summary(results: dict) -> None:
    """What ``experiments.power_gain`` prints of its results."""
    print(
        f"{results['episodes_done']} episodes; Cd0 = {results['cd0']:.4f}; last "
        f"episode's mean over t >= {results['t_late']:g} per seed: eta "
        f"{np.round(results['eta_late_mean'][-1], 4).tolist()}, eps2 "
        f"{np.round(results['eps2_late_mean'][-1], 3).tolist()}"
    )
    if results.get("static_eta_max"):
        m = results["static_eta_max"]
        print(
            f"best static eta along eps1 = -eps2: {m['eta']:.4f} at eps2 = "
            f"{m['eps2']:.3f} (static sweep)"
        )
    print_files(results)


def ablation_table(result: dict) -> None:
    """What ``experiments.kalman_ablation`` prints of its results."""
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


def stopped(results: dict, settings, prog: str, path) -> None:
    """The line that says how to continue a run that stopped early."""
    if results["episodes_done"] < settings.episodes:
        print(
            f"stopped after {results['episodes_done']} of {settings.episodes} "
            f"episodes; continue with: {prog} --resume {path}"
        )
