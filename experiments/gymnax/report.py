"""What a TD3 run on gymnax prints: the finished or stopped run's line, and the
command's last line (the final deterministic evaluation per seed)."""

from __future__ import annotations


def finished(run_dir, episodes: int) -> None:
    """A resume of a finished run: nothing is trained."""
    print(f"{run_dir}: the run is finished ({episodes} episodes); its "
          "figure is redrawn from its summary", flush=True)


def stopped(run_dir, done: int, episodes: int) -> None:
    """A run stopped early (``stop_after``) and how to continue it."""
    print(f"stopped after episode {done} of {episodes}; continue with "
          f"--resume {run_dir}", flush=True)


def final_evaluation(settings, results: dict, run_dir) -> None:
    """What ``experiments.td3_gymnax`` prints of its results."""
    per_seed = ", ".join(f"{x:.1f}" for x in results["final_eval_per_seed"])
    print(
        f"{settings.env} {settings.protocol}: final deterministic eval "
        f"mean {results['final_eval_mean']:.1f} ± {results['final_eval_std']:.1f} "
        f"(min {results['final_eval_min']:.1f}); per seed [{per_seed}]; run folder "
        f"{run_dir}"
    )
