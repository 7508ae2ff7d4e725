"""What the tank commands print: a run's summary, the study's table."""

from __future__ import annotations


def study_table(results: dict) -> None:
    """What ``experiments.tank_study`` prints of its results."""
    rows = results["rows"]
    print(f"figure {results['figure']}")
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
    print(f"study folder {results['run_dir']}; table {results['run_dir']}/study.json")


def run_summary(results: dict, settings) -> None:
    """What ``experiments.tank_drag_reduction`` prints of its results."""
    ref = results.get("reference") or {}
    print(f"final late-window Cd per seed: {results['final_cd_late_per_seed']}")
    if ref:
        print(
            f"95 % of the best static reduction (Cd <= {ref['target_cd_95']:.3f}): "
            f"{ref['seeds_reaching_95']} of {settings.seeds} seeds, first episodes "
            f"{ref['first_episode_reaching_95']}"
        )
    if "eta_late_mean" in results:
        print(f"eta, last episode per seed: {results['eta_late_mean'][-1]}")
    print(f"run folder {results['run_dir']}")
    if results.get("figures"):
        print(f"figures: {', '.join(results['figures'])}")
    print(f"summary: {results['summary_json']}")
