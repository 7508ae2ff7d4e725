"""TD3 learns to cut the main cylinder's drag on the simulated flow (the main job).

    python -m experiments.drag_reduction                      # the paper's task, 1 seed
    python -m experiments.drag_reduction --seeds 5 --run-dir runs/drag-paper
    python -m experiments.drag_reduction --resume runs/drag-paper
    python -m experiments.drag_reduction --case I --sensor-noise 0.5 --seeds 5

Fan et al. (arXiv 2003.03419), Sec. 3.1 and Table 1: from the developed wake at t = 80
D/U, every 0.12 D/U the agent observes the main cylinder's (Cd, Cl) and sets the two
control cylinders' rotation rates eps = a eps_max (eps_max 5); after each episode
(t = 130, 417 actions) 1000 critic updates. Default reward -sgn(Cd) Cd^2 (case III's)
without the Kalman filter, as the published simulation ran. ``--case`` sets the reward
and the filter as the paper's cases do (I: -sgn(Cd) Cd^2 - 0.1 Cl^2 with the filter,
II: the same without, III: -sgn(Cd) Cd^2 with the filter).

All seeds train as one vmapped program (sharded over the devices when there are
several); the run folder holds config.json, metrics.csv, traces/, the checkpoint of
every episode, summary.json and the figures. A killed run continues bit for bit with
``--resume RUN_DIR``.
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import sys
import time


def add_common_arguments(p: argparse.ArgumentParser, *, episodes: int = 10):
    """Options shared by the flow-control experiments."""
    p.add_argument(
        "--preset",
        default="paper",
        help="flow preset: paper (g/D 0.025) or published_code (g/D 0.2)",
    )
    p.add_argument("--cells-per-d", type=int, default=24)
    p.add_argument(
        "--projections",
        type=int,
        default=2,
        help="2: Lily-Pad's Heun (default); 1: the faster lagged pressure",
    )
    p.add_argument("--t-start", type=float, default=80.0)
    p.add_argument(
        "--t-end",
        type=float,
        default=130.0,
        help="end of each episode in D/U (short for smoke runs)",
    )
    p.add_argument(
        "--sensor-noise",
        type=float,
        default=0.0,
        help="std of Gaussian noise added to the observed (Cd, Cl)",
    )
    p.add_argument("--eps-max", type=float, default=5.0)
    p.add_argument("--episodes", type=int, default=episodes)
    p.add_argument("--seeds", type=int, default=1, help="seeds trained at once")
    p.add_argument("--seed", type=int, default=0, help="base seed; seed i: fold_in")
    p.add_argument(
        "--eval-every",
        type=int,
        default=None,
        help="evaluate the deterministic policy every K episodes",
    )
    p.add_argument(
        "--chunk",
        type=int,
        default=None,
        help="actions per compiled call (default: about 5 s of work on a 2-core CPU)",
    )
    p.add_argument("--updates", type=int, default=1000)
    p.add_argument("--lr", type=float, default=1e-4)
    p.add_argument("--batch", type=int, default=512)
    p.add_argument("--hidden", type=int, nargs="+", default=[256, 256])
    p.add_argument("--run-dir", type=pathlib.Path, default=None)
    p.add_argument("--resume", type=pathlib.Path, default=None, metavar="RUN_DIR")
    p.add_argument(
        "--reference",
        type=pathlib.Path,
        default=None,
        help="static sweep folder (default runs/sweep-<preset>)",
    )
    p.add_argument("--json", type=pathlib.Path, default=None)
    p.add_argument("--no-progress", action="store_true")
    p.add_argument(
        "--distributed",
        action="store_true",
        help="jax.distributed.initialize() first (multi-host runs)",
    )
    p.add_argument("--stop-after", type=int, default=None, help=argparse.SUPPRESS)
    return p


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m experiments.drag_reduction",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    add_common_arguments(p)
    p.add_argument("--case", default=None, help="I, II or III (reward and filter)")
    p.add_argument("--reward", default=None, help="drag (default) or drag-lift")
    p.add_argument("--filter", default=None, help="none (default) or kalman")
    p.add_argument("--explore-std", type=float, default=0.1)
    return p


def common_settings(args) -> dict:
    return dict(
        preset=args.preset,
        cells_per_d=args.cells_per_d,
        projections=args.projections,
        t_start=args.t_start,
        t_end=args.t_end,
        sensor_noise=args.sensor_noise,
        eps_max=args.eps_max,
        episodes=args.episodes,
        seeds=args.seeds,
        seed=args.seed,
        eval_every=args.eval_every,
        chunk=args.chunk,
        updates=args.updates,
        learning_rate=args.lr,
        batch_size=args.batch,
        hidden=tuple(args.hidden),
        explore_std=args.explore_std,
    )


def settings_from_args(args):
    from experiments.flow_control import Settings, SettingsError

    if args.case is not None and (args.reward is not None or args.filter is not None):
        raise SettingsError(
            "--case sets the reward and the filter; give one or the other"
        )
    if args.reward == "power":
        raise SettingsError(
            "--reward must be drag or drag-lift here "
            "(the power task is python -m experiments.power_gain)"
        )
    return Settings(
        **common_settings(args),
        case=args.case,
        reward=args.reward or "drag",
        filter=args.filter or "none",
    )


def default_run_dir(settings) -> pathlib.Path:
    stamp = time.strftime("%Y%m%d-%H%M%S")
    return pathlib.Path("runs") / f"{settings.reward}-{settings.preset}-{stamp}"


def check_args(args) -> None:
    from experiments.flow_control import SettingsError

    if (
        args.resume is not None
        and args.run_dir is not None
        and (args.resume.resolve() != args.run_dir.resolve())
    ):
        raise SettingsError("give --resume RUN_DIR or --run-dir, not two folders")
    if args.stop_after is not None and args.stop_after < 1:
        raise SettingsError(f"--stop-after must be >= 1, got {args.stop_after}")


def settings_for_resume(run_dir, given, defaults):
    """The run folder's settings, with any option given on the command line checked
    against them: ``--resume RUN_DIR`` alone continues the run as it was started; an
    option that contradicts the stored run is refused, naming the setting."""
    from experiments.flow_control import SettingsError, settings_from_run

    stored = settings_from_run(run_dir)
    a, b, d = stored.to_dict(), given.to_dict(), defaults.to_dict()
    for k in a:
        if k != "case" and b[k] != d[k] and b[k] != a[k]:
            raise SettingsError(
                f"--resume: setting {k!r} is {a[k]!r} in the run folder but "
                f"{b[k]!r} here"
            )
    return stored


def main(
    argv=None, *, build_settings=settings_from_args, parser=None, describe=None
) -> int:
    """Parse, validate (exit 2 with one line on bad input), run, print the result."""
    from experiments.flow_control import SettingsError, check_run_dir, run

    parser = parser or build_parser()
    args = parser.parse_args(argv)
    try:
        check_args(args)
        settings = build_settings(args)
        if args.resume is not None:
            check_run_dir(args.resume, resume=True)
            defaults = build_settings(parser.parse_args([]))
            settings = settings_for_resume(args.resume, settings, defaults)
        run_dir = args.resume or args.run_dir or default_run_dir(settings)
        check_run_dir(run_dir, resume=args.resume is not None)
        settings.task()  # validates the flow configuration before any compile
    except SettingsError as err:
        parser.exit(2, f"{parser.prog}: error: {err}\n")
    if args.distributed or os.environ.get("JAX_COORDINATOR_ADDRESS"):
        import jax

        jax.distributed.initialize()
    try:
        results = run(
            settings,
            run_dir,
            resume=args.resume is not None,
            progress=not args.no_progress,
            reference=args.reference,
            stop_after=args.stop_after,
        )
    except SettingsError as err:
        parser.exit(2, f"{parser.prog}: error: {err}\n")
    if args.json is not None:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(results, indent=2))
    (describe or print_summary)(results)
    return 0


def print_summary(results: dict) -> None:
    per_seed = ", ".join(f"{x:.3f}" for x in results["final_cd_late_per_seed"])
    print(
        f"{results['episodes_done']} episodes; last episode's mean Cd over "
        f"t >= t_start + 5, per seed: [{per_seed}]; run folder {results['run_dir']}"
    )
    print(
        f"wall time of the episodes {results['wall_s_episodes']:.0f} s "
        f"({results['wall_s_episodes'] / 60:.1f} min; this invocation "
        f"{results['wall_s_this_invocation']:.0f} s)"
    )
    ref = results.get("reference")
    if ref:
        first = ref["first_episode_reaching_95"]
        print(
            f"static reference: Cd0 {ref['cd0']:.3f}, Cd* {ref['cd_star']:.3f}; 95 % "
            f"of the best reduction (Cd <= {ref['target_cd_95']:.3f}) reached by "
            f"{ref['seeds_reaching_95']} of {len(first)} seeds, first at episodes "
            f"{first}"
        )


if __name__ == "__main__":
    sys.exit(main())
